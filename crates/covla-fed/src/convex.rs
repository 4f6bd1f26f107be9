//! Heterogeneous convex quadratics with closed-form answers: the proving ground of the strategies.
//!
//! Client i has f_i(x) = ½(x − c_i)ᵀA_i(x − c_i), A_i ≻ 0. With weights p_i:
//!
//! | quantity | closed form |
//! |---|---|
//! | minimiser of Σ p_i f_i | x* = (Σ p_i A_i)⁻¹ Σ p_i A_i c_i |
//! | FedAvg/DiLoCo fixed point, K GD steps of size η | (Σ p_i Q_i)⁻¹ Σ p_i Q_i c_i, Q_i = I − (I − ηA_i)^K |
//! | FedProx fixed point, exact prox | (Σ p_i M_i)⁻¹ Σ p_i M_i c_i, M_i = (A_i + μI)⁻¹A_i |
//! | consensus ADMM, any ρ > 0 | x* with p_i = 1/N (or the pooled weights with sample weighting) |

use covla_params::{DType, Data, ParamSet, Role};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, StandardNormal};

use crate::linalg::Mat;
use crate::optim::{Optimizer, OptimizerConfig};
use crate::sim::{Federation, sample_participants};
use crate::{FedError, LocalJob, LocalReport, LocalTrainer, StrategyConfig, TrainError};

/// Name of the single tensor of a quadratic's parameter set.
pub const PARAM: &str = "x";

/// f(x) = ½(x − c)ᵀA(x − c).
#[derive(Debug, Clone)]
pub struct Quadratic {
    /// Curvature, symmetric positive definite.
    pub a: Mat,
    /// Minimiser.
    pub c: Vec<f64>,
}

impl Quadratic {
    /// f(x).
    pub fn loss(&self, x: &[f64]) -> f64 {
        let d: Vec<f64> = x.iter().zip(&self.c).map(|(a, b)| a - b).collect();
        0.5 * self.a.matvec(&d).iter().zip(&d).map(|(a, b)| a * b).sum::<f64>()
    }

    /// ∇f(x) = A(x − c).
    pub fn grad(&self, x: &[f64]) -> Vec<f64> {
        let d: Vec<f64> = x.iter().zip(&self.c).map(|(a, b)| a - b).collect();
        self.a.matvec(&d)
    }

    /// argmin_x scale·f(x) + ρ/2‖x − v‖² = (scale·A + ρI)⁻¹(scale·A·c + ρv).
    pub fn prox(&self, scale: f64, rho: f64, v: &[f64]) -> Result<Vec<f64>, FedError> {
        let n = self.c.len();
        let mut lhs =
            Mat { data: self.a.data.iter().map(|x| x * scale).collect(), ..self.a.clone() };
        for i in 0..n {
            lhs.set(i, i, lhs.at(i, i) + rho);
        }
        let ac = self.a.matvec(&self.c);
        let rhs: Vec<f64> = ac.iter().zip(v).map(|(a, b)| scale * a + rho * b).collect();
        lhs.solve(&rhs)
    }
}

/// How a quadratic client solves its local problem.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LocalSolver {
    /// The exact minimiser (the ADMM x-step in closed form); steps are ignored.
    Exact,
    /// K steps of an optimiser on the local objective.
    Steps(OptimizerConfig),
}

/// A client of a quadratic problem as a [`LocalTrainer`].
#[derive(Debug, Clone)]
pub struct QuadraticTrainer {
    q: Quadratic,
    x: ParamSet,
    solver: LocalSolver,
    opt: Option<Optimizer>,
    samples: u64,
}

impl QuadraticTrainer {
    /// A trainer for `q` starting at zero, storing x in `dtype`.
    pub fn new(q: Quadratic, solver: LocalSolver, samples: u64, dtype: DType) -> Self {
        let x = zeros(q.c.len(), dtype);
        let opt = match solver {
            LocalSolver::Exact => None,
            LocalSolver::Steps(cfg) => Some(Optimizer::new(cfg)),
        };
        Self { q, x, solver, opt, samples }
    }

    fn x_vec(&self) -> Result<Vec<f64>, TrainError> {
        Ok(self.x.require(PARAM)?.to_f64_vec())
    }
}

fn zeros(d: usize, dtype: DType) -> ParamSet {
    let mut p = ParamSet::new();
    // A fresh set cannot hold a duplicate name.
    let _ = p.insert(PARAM, vec![d], Role::Full, Data::zeros(dtype, d));
    p
}

fn vector(p: &ParamSet) -> Result<Vec<f64>, TrainError> {
    Ok(p.require(PARAM)?.to_f64_vec())
}

impl LocalTrainer for QuadraticTrainer {
    fn load(&mut self, params: &ParamSet) -> Result<(), TrainError> {
        let v = vector(params)?;
        let dtype = self.x.require(PARAM)?.dtype();
        let n = self.q.c.len();
        if v.len() != n {
            return Err(format!("expected {n} parameters, got {}", v.len()).into());
        }
        self.x = zeros(n, dtype);
        if let Some(t) = self.x.get_mut(PARAM) {
            t.set_data(PARAM, Data::from_f64(dtype, &v))?;
        }
        Ok(())
    }

    fn params(&self) -> Result<ParamSet, TrainError> {
        Ok(self.x.clone())
    }

    fn train(&mut self, job: &LocalJob<'_>) -> Result<LocalReport, TrainError> {
        let center = match job.prox {
            Some(p) => Some((p.rho, vector(p.center)?)),
            None => None,
        };
        let dtype = self.x.require(PARAM)?.dtype();
        match self.solver {
            LocalSolver::Exact => {
                let loss = self.q.loss(&self.x_vec()?);
                let x = match &center {
                    Some((rho, v)) => self.q.prox(job.loss_scale, *rho, v)?,
                    None => self.q.c.clone(),
                };
                self.load(&{
                    let mut p = zeros(x.len(), dtype);
                    p.get_mut(PARAM).map(|t| t.set_data(PARAM, Data::from_f64(dtype, &x)));
                    p
                })?;
                Ok(LocalReport { steps: 1, mean_loss: loss })
            }
            LocalSolver::Steps(_) => {
                let mut total = 0.0;
                for _ in 0..job.steps {
                    let x = self.x_vec()?;
                    total += self.q.loss(&x);
                    let mut g: Vec<f64> =
                        self.q.grad(&x).iter().map(|v| job.loss_scale * v).collect();
                    if let Some((rho, v)) = &center {
                        for ((gk, xk), vk) in g.iter_mut().zip(&x).zip(v) {
                            *gk += rho * (xk - vk);
                        }
                    }
                    let mut grad = zeros(g.len(), DType::F64);
                    if let Some(t) = grad.get_mut(PARAM) {
                        t.set_data(PARAM, Data::F64(g))?;
                    }
                    if let Some(opt) = self.opt.as_mut() {
                        opt.step(&mut self.x, &grad)?;
                    }
                }
                Ok(LocalReport { steps: job.steps, mean_loss: total / job.steps.max(1) as f64 })
            }
        }
    }

    fn reset_optimizer(&mut self) {
        if let Some(o) = self.opt.as_mut() {
            o.reset();
        }
    }

    fn num_samples(&self) -> u64 {
        self.samples
    }
}

/// N heterogeneous quadratic clients.
#[derive(Debug, Clone)]
pub struct QuadraticProblem {
    /// Client objectives.
    pub clients: Vec<Quadratic>,
    /// Sample count per client (FedAvg weights, sample-weighted ADMM).
    pub samples: Vec<u64>,
}

impl QuadraticProblem {
    /// A seeded random problem: A_i = M_i M_iᵀ/d + 0.2·I with client-specific scales (curvature
    /// roughly in [0.2, 8]), c_i ~ N(0, 4I) apart, and sample counts in [50, 500]
    /// (`equal_samples` makes them all 100).
    pub fn random(n: usize, d: usize, seed: u64, equal_samples: bool) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut clients = Vec::with_capacity(n);
        let mut samples = Vec::with_capacity(n);
        for _ in 0..n {
            let scale = rng.random_range(0.25..2.0);
            let m: Vec<f64> = (0..d * d).map(|_| StandardNormal.sample(&mut rng)).collect();
            let mut a = Mat::zeros(d, d);
            for i in 0..d {
                for j in 0..d {
                    let v: f64 = (0..d).map(|k| m[i * d + k] * m[j * d + k]).sum();
                    a.set(i, j, scale * v / d as f64 + if i == j { 0.2 } else { 0.0 });
                }
            }
            let c: Vec<f64> = (0..d)
                .map(|_| 2.0 * Distribution::<f64>::sample(&StandardNormal, &mut rng))
                .collect();
            clients.push(Quadratic { a, c });
            samples.push(if equal_samples { 100 } else { rng.random_range(50..=500) });
        }
        Self { clients, samples }
    }

    /// The reference's scalar case: N = 2, a = (1, 10), c = (0, 1), equal samples.
    pub fn scalar_oracle() -> Self {
        let q =
            |a: f64, c: f64| Quadratic { a: Mat { rows: 1, cols: 1, data: vec![a] }, c: vec![c] };
        Self { clients: vec![q(1.0, 0.0), q(10.0, 1.0)], samples: vec![1, 1] }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.clients.first().map(|q| q.c.len()).unwrap_or(0)
    }

    /// Equal weights 1/N.
    pub fn uniform_weights(&self) -> Vec<f64> {
        vec![1.0 / self.clients.len() as f64; self.clients.len()]
    }

    /// Sample weights n_i/Σn (the pooled loss).
    pub fn sample_weights(&self) -> Vec<f64> {
        let t: u64 = self.samples.iter().sum();
        self.samples.iter().map(|&n| n as f64 / t as f64).collect()
    }

    fn weighted_fixed_point(&self, w: &[f64], m: &[Mat]) -> Result<Vec<f64>, FedError> {
        let d = self.dim();
        let mut lhs = Mat::zeros(d, d);
        let mut rhs = vec![0.0; d];
        for ((q, mi), &wi) in self.clients.iter().zip(m).zip(w) {
            lhs = lhs.add_scaled(wi, mi);
            for (r, v) in rhs.iter_mut().zip(mi.matvec(&q.c)) {
                *r += wi * v;
            }
        }
        lhs.solve(&rhs)
    }

    /// x* = argmin Σ w_i f_i.
    pub fn minimizer(&self, w: &[f64]) -> Result<Vec<f64>, FedError> {
        let a: Vec<Mat> = self.clients.iter().map(|q| q.a.clone()).collect();
        self.weighted_fixed_point(w, &a)
    }

    /// FedAvg's (and DiLoCo's) fixed point with K GD steps of size η from z.
    pub fn fedavg_fixed_point(&self, eta: f64, k: u32, w: &[f64]) -> Result<Vec<f64>, FedError> {
        let d = self.dim();
        let q: Vec<Mat> = self
            .clients
            .iter()
            .map(|c| {
                let step = Mat::eye(d).add_scaled(-eta, &c.a);
                Ok(Mat::eye(d).add_scaled(-1.0, &step.pow(k)?))
            })
            .collect::<Result<_, FedError>>()?;
        self.weighted_fixed_point(w, &q)
    }

    /// FedProx's fixed point with an exact local prox of weight μ.
    pub fn fedprox_fixed_point(&self, mu: f64, w: &[f64]) -> Result<Vec<f64>, FedError> {
        let d = self.dim();
        let m: Vec<Mat> = self
            .clients
            .iter()
            .map(|c| {
                let mut s = c.a.clone();
                for i in 0..d {
                    s.set(i, i, s.at(i, i) + mu);
                }
                s.solve_mat(&c.a)
            })
            .collect::<Result<_, _>>()?;
        self.weighted_fixed_point(w, &m)
    }

    /// Largest row sum of |A_i| over clients: a bound on the curvature, for safe step sizes.
    pub fn curvature_bound(&self) -> f64 {
        self.clients
            .iter()
            .flat_map(|q| {
                (0..q.a.rows).map(move |i| (0..q.a.cols).map(|j| q.a.at(i, j).abs()).sum::<f64>())
            })
            .fold(0.0, f64::max)
    }

    /// The pooled problem as one client (centralized training): f = Σ p_i f_i up to a constant.
    pub fn pooled(&self, w: &[f64]) -> Result<Quadratic, FedError> {
        let d = self.dim();
        let mut a = Mat::zeros(d, d);
        for (q, &wi) in self.clients.iter().zip(w) {
            a = a.add_scaled(wi, &q.a);
        }
        let c = self.minimizer(w)?;
        Ok(Quadratic { a, c })
    }

    /// Zero initial parameters.
    pub fn init(&self, dtype: DType) -> ParamSet {
        zeros(self.dim(), dtype)
    }

    /// One trainer per client.
    pub fn trainers(&self, solver: LocalSolver, dtype: DType) -> Vec<Box<dyn LocalTrainer>> {
        self.clients
            .iter()
            .zip(&self.samples)
            .map(|(q, &n)| {
                Box::new(QuadraticTrainer::new(q.clone(), solver, n, dtype))
                    as Box<dyn LocalTrainer>
            })
            .collect()
    }
}

/// Relative distance ‖z − target‖ / ‖target‖ (absolute when the target is 0).
pub fn relative_distance(z: &ParamSet, target: &[f64]) -> Result<f64, FedError> {
    let v = vector(z).map_err(FedError::Train)?;
    let num: f64 = v.iter().zip(target).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
    let den: f64 = target.iter().map(|x| x * x).sum::<f64>().sqrt();
    Ok(if den > 0.0 { num / den } else { num })
}

/// The consensus/global value of a run, as a vector.
pub fn global_vector(fed: &Federation) -> Result<Vec<f64>, FedError> {
    vector(&fed.server.global()).map_err(FedError::Train)
}

/// Runs `rounds` rounds of `config` on `problem` and returns z after each round.
pub fn run(
    problem: &QuadraticProblem,
    config: &StrategyConfig,
    solver: LocalSolver,
    rounds: usize,
    steps: usize,
    participation: f64,
    seed: u64,
) -> Result<Vec<Vec<f64>>, FedError> {
    let trainers = if matches!(config, StrategyConfig::Centralized) {
        let w = problem.sample_weights();
        let n: u64 = problem.samples.iter().sum();
        vec![Box::new(QuadraticTrainer::new(problem.pooled(&w)?, solver, n, DType::F64))
            as Box<dyn LocalTrainer>]
    } else {
        problem.trainers(solver, DType::F64)
    };
    let mut fed = Federation::new(config, &problem.init(DType::F64), trainers)?;
    let mut rng = crate::sim::rng(seed);
    let n = fed.clients.len();
    let mut out = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        if participation >= 1.0 {
            fed.full_round(steps)?;
        } else {
            let who = sample_participants(n, participation, &mut rng);
            fed.round(&who, steps)?;
        }
        out.push(global_vector(&fed)?);
    }
    Ok(out)
}

/// Settings of the side-by-side comparison behind `covla convex`.
#[derive(Debug, Clone, Copy)]
pub struct Comparison {
    /// Clients N.
    pub clients: usize,
    /// Dimension d.
    pub dim: usize,
    /// Rounds.
    pub rounds: usize,
    /// Local GD steps K per round.
    pub local_steps: usize,
    /// Co-VLA's ρ (and FedProx's μ).
    pub rho: f64,
    /// Co-VLA's α.
    pub alpha: f64,
    /// Fraction of clients per round.
    pub participation: f64,
    /// Problem and participation seed.
    pub seed: u64,
}

/// One algorithm's relative distance to the centralized optimum, by round.
#[derive(Debug, Clone)]
pub struct Curve {
    /// Algorithm label.
    pub label: String,
    /// ‖z_r − x*‖/‖x*‖ after round r (r from 1).
    pub distance: Vec<f64>,
}

/// Runs Co-VLA, FedAvg, FedProx, DiLoCo and centralized training on one random problem with
/// equal client sizes (so the centralized optimum is the minimiser of the sum of client losses),
/// every method taking K gradient steps of the same size per round.
pub fn compare(c: &Comparison) -> Result<Vec<Curve>, FedError> {
    if c.clients == 0 || c.dim == 0 || c.rounds == 0 || c.local_steps == 0 {
        return Err(FedError::Config(
            "clients, dim, rounds and local steps must be positive".into(),
        ));
    }
    let p = QuadraticProblem::random(c.clients, c.dim, c.seed, true);
    let x_star = p.minimizer(&p.uniform_weights())?;
    let eta = 1.0 / (p.curvature_bound() + c.rho);
    let gd = LocalSolver::Steps(OptimizerConfig::gd(eta));
    let admm = |alpha: f64| {
        StrategyConfig::CoVla(crate::admm::CoVlaConfig { rho: c.rho, alpha, ..Default::default() })
    };
    let mut runs = vec![(format!("Co-VLA (rho={}, alpha={})", c.rho, c.alpha), admm(c.alpha))];
    if c.alpha != 1.0 {
        runs.push((format!("Co-VLA (rho={}, alpha=1)", c.rho), admm(1.0)));
    }
    runs.extend([
        ("FedAvg".to_string(), StrategyConfig::FedAvg { persist_optimizer: false }),
        (
            format!("FedProx (mu={})", c.rho),
            StrategyConfig::FedProx { mu: c.rho, persist_optimizer: false },
        ),
        (
            "DiLoCo (0.7, 0.9)".to_string(),
            StrategyConfig::DiLoCo { outer_lr: 0.7, outer_momentum: 0.9 },
        ),
        ("centralized".to_string(), StrategyConfig::Centralized),
    ]);
    runs.into_iter()
        .map(|(label, cfg)| {
            let frac =
                if matches!(cfg, StrategyConfig::Centralized) { 1.0 } else { c.participation };
            let zs = run(&p, &cfg, gd, c.rounds, c.local_steps, frac, c.seed)?;
            let den = x_star.iter().map(|v| v * v).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
            let distance = zs
                .iter()
                .map(|z| {
                    z.iter().zip(&x_star).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt() / den
                })
                .collect();
            Ok(Curve { label, distance })
        })
        .collect()
}
