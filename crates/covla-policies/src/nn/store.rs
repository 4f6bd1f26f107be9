//! Named model variables. Names are the checkpoint keys, so loading and saving go by name.

use std::collections::{BTreeSet, HashMap};

use covla_params::{ParamSet, Role};

use super::{Device, Kind, Tensor, paramset_tensor, tensor_from_param};
use crate::{PolicyError, Result};

/// How a new variable is filled before any checkpoint is loaded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// All zeros (LoRA B, biases of adapters).
    Zeros,
    /// All ones (norm weights, SoRA gates).
    Ones,
    /// Uniform in `[-bound, bound]` (PyTorch's Linear/Conv default with bound = 1/sqrt(fan_in)).
    Uniform(f64),
    /// Normal with mean 0 (embeddings).
    Normal(f64),
}

/// One variable and whether the optimiser updates it.
#[derive(Debug)]
pub struct Param {
    /// The variable (a leaf tensor; modules hold shallow clones of it).
    pub tensor: Tensor,
    /// Whether it receives gradients.
    pub trainable: bool,
    /// Its role towards the federated strategies.
    pub role: Role,
    /// How it was filled at registration (what [`ParamStore::reinit_seeded`] redraws).
    pub init: Init,
}

/// An ordered collection of named variables on one device.
#[derive(Debug)]
pub struct ParamStore {
    device: Device,
    kind: Kind,
    entries: Vec<(String, Param)>,
    index: HashMap<String, usize>,
}

impl ParamStore {
    /// An empty store whose new variables get `kind` and live on `device`.
    pub fn new(device: Device, kind: Kind) -> Self {
        Self { device, kind, entries: Vec::new(), index: HashMap::new() }
    }

    /// The device of every variable.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The default kind of new variables.
    pub fn kind(&self) -> Kind {
        self.kind
    }

    /// Registers a frozen variable of the store's kind; returns a handle sharing its storage.
    pub fn var(&mut self, name: &str, shape: &[i64], init: Init) -> Result<Tensor> {
        self.var_with(name, shape, init, self.kind, Role::infer(name))
    }

    /// Registers a variable of a given kind and role.
    pub fn var_with(
        &mut self,
        name: &str,
        shape: &[i64],
        init: Init,
        kind: Kind,
        role: Role,
    ) -> Result<Tensor> {
        if self.index.contains_key(name) {
            return Err(PolicyError::Config(format!("variable `{name}` registered twice")));
        }
        let opts = (kind, self.device.tch());
        let t = tch::no_grad(|| -> Result<Tensor> {
            Ok(match init {
                Init::Zeros => Tensor::f_zeros(shape, opts)?,
                Init::Ones => Tensor::f_ones(shape, opts)?,
                Init::Uniform(b) => {
                    let mut t = Tensor::f_empty(shape, opts)?;
                    let _ = t.f_uniform_(-b, b)?;
                    t
                }
                Init::Normal(s) => {
                    let mut t = Tensor::f_empty(shape, opts)?;
                    let _ = t.f_normal_(0.0, s)?;
                    t
                }
            })
        })?;
        let handle = t.shallow_clone();
        self.index.insert(name.to_string(), self.entries.len());
        self.entries.push((name.to_string(), Param { tensor: t, trainable: false, role, init }));
        Ok(handle)
    }

    /// Redraws every variable from its registration [`Init`] with a generator per variable,
    /// seeded from `seed` and the variable's name: the same seed gives the same weights
    /// whatever else uses libtorch's global generator meanwhile (other threads, tests).
    pub fn reinit_seeded(&mut self, seed: u64) -> Result<()> {
        let device = self.device.tch();
        tch::no_grad(|| -> Result<()> {
            for (name, p) in &mut self.entries {
                // FNV-1a of the name: a stable per-variable stream independent of order.
                let h = name.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
                    (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
                });
                let mut rng = SplitMix64(seed ^ h.rotate_left(17));
                let n = p.tensor.numel();
                let vals: Vec<f32> = match p.init {
                    Init::Zeros => vec![0.0; n],
                    Init::Ones => vec![1.0; n],
                    Init::Uniform(b) => {
                        (0..n).map(|_| ((2.0 * rng.unit() - 1.0) * b) as f32).collect()
                    }
                    Init::Normal(s) => (0..n).map(|_| (rng.normal() * s) as f32).collect(),
                };
                let t = Tensor::f_from_slice(&vals)?
                    .f_reshape(p.tensor.size())?
                    .f_to_kind(p.tensor.kind())?
                    .f_to_device(device)?;
                p.tensor.f_copy_(&t)?;
            }
            Ok(())
        })
    }

    /// Removes a variable (an adapter being dropped); modules must drop their handles too.
    pub fn remove(&mut self, name: &str) -> Option<Param> {
        let i = self.index.remove(name)?;
        let (_, p) = self.entries.remove(i);
        for (j, (n, _)) in self.entries.iter().enumerate().skip(i) {
            self.index.insert(n.clone(), j);
        }
        Some(p)
    }

    /// The variable called `name`.
    pub fn get(&self, name: &str) -> Option<&Param> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }

    /// Variables in registration order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Param)> {
        self.entries.iter().map(|(n, p)| (n.as_str(), p))
    }

    /// Number of variables.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when nothing is registered.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Total element count.
    pub fn numel(&self) -> usize {
        self.entries.iter().map(|(_, p)| p.tensor.numel()).sum()
    }

    /// Marks exactly the variables for which `pred` holds as trainable.
    pub fn set_trainable_where(&mut self, mut pred: impl FnMut(&str, &Param) -> bool) {
        for (n, p) in &mut self.entries {
            let on = pred(n, p);
            p.trainable = on;
            let _ = p.tensor.set_requires_grad(on);
        }
    }

    /// Names of the trainable variables, in order.
    pub fn trainable_names(&self) -> Vec<String> {
        self.entries.iter().filter(|(_, p)| p.trainable).map(|(n, _)| n.clone()).collect()
    }

    /// The trainable variables, in order.
    pub fn trainable(&self) -> Vec<(&str, &Tensor)> {
        self.entries
            .iter()
            .filter(|(_, p)| p.trainable)
            .map(|(n, p)| (n.as_str(), &p.tensor))
            .collect()
    }

    /// Elements of the trainable variables.
    pub fn trainable_numel(&self) -> usize {
        self.entries.iter().filter(|(_, p)| p.trainable).map(|(_, p)| p.tensor.numel()).sum()
    }

    /// Clears the gradients of every variable.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.entries {
            p.tensor.zero_grad();
        }
    }

    /// Copies tensors into the variables of the same names, keeping each source tensor's dtype
    /// (so a later save reproduces its bytes). With `strict`, the sources must name every
    /// variable; any unknown name, missing name or wrong shape fails before anything changes.
    pub fn load_tensors(
        &mut self,
        tensors: &[(String, Tensor)],
        source_name: &str,
        strict: bool,
    ) -> Result<()> {
        let mut problems = Vec::new();
        let mut seen = BTreeSet::new();
        for (name, t) in tensors {
            match self.get(name) {
                None => problems.push(format!("unknown key `{name}` {:?}", t.size())),
                Some(p) if p.tensor.size() != t.size() => problems.push(format!(
                    "`{name}` has shape {:?} in the checkpoint, the model has {:?}",
                    t.size(),
                    p.tensor.size()
                )),
                Some(_) if !t.is_floating_point() => problems
                    .push(format!("`{name}` has kind {:?}, not a floating-point type", t.kind())),
                Some(_) => {}
            }
            seen.insert(name.as_str());
        }
        if strict {
            for (name, p) in &self.entries {
                if !seen.contains(name.as_str()) {
                    problems.push(format!("missing key `{name}` {:?}", p.tensor.size()));
                }
            }
        }
        if !problems.is_empty() {
            return Err(PolicyError::Checkpoint { source_name: source_name.into(), problems });
        }
        let device = self.device.tch();
        tch::no_grad(|| -> Result<()> {
            for (name, t) in tensors {
                if let Some(&i) = self.index.get(name) {
                    let src = t.f_to_device(device)?.f_contiguous()?;
                    self.entries[i].1.tensor.set_data(&src);
                }
            }
            Ok(())
        })
    }

    /// Loads from a parameter set (by name; see [`ParamStore::load_tensors`]).
    pub fn load_paramset(&mut self, set: &ParamSet, source_name: &str, strict: bool) -> Result<()> {
        let tensors = set
            .iter()
            .map(|(n, t)| Ok((n.to_string(), tensor_from_param(t, Device::Cpu)?)))
            .collect::<Result<Vec<_>>>()?;
        self.load_tensors(&tensors, source_name, strict)
    }

    /// Copies the values of `set` into existing variables of the same name and shape, keeping
    /// the variables' kinds (what a federated round does). Unknown names are an error.
    pub fn assign_paramset(&mut self, set: &ParamSet) -> Result<()> {
        let mut problems = Vec::new();
        for (name, t) in set.iter() {
            match self.get(name) {
                None => problems.push(format!("unknown key `{name}`")),
                Some(p) => {
                    let want: Vec<usize> = p.tensor.size().iter().map(|&d| d as usize).collect();
                    if want.as_slice() != t.shape() {
                        problems.push(format!(
                            "`{name}` has shape {:?}, the model has {want:?}",
                            t.shape()
                        ));
                    }
                }
            }
        }
        if !problems.is_empty() {
            return Err(PolicyError::Checkpoint { source_name: "parameter set".into(), problems });
        }
        tch::no_grad(|| -> Result<()> {
            for (name, t) in set.iter() {
                if let Some(&i) = self.index.get(name) {
                    let dst = &mut self.entries[i].1.tensor;
                    let src = tensor_from_param(t, self.device)?.f_to_kind(dst.kind())?;
                    dst.f_copy_(&src)?;
                }
            }
            Ok(())
        })
    }

    /// The variables for which `keep` holds, as a parameter set (bit-exact copies), each with
    /// its role, or [`Role::Frozen`] when it is not trainable.
    pub fn to_paramset(&self, mut keep: impl FnMut(&str, &Param) -> bool) -> Result<ParamSet> {
        let mut set = ParamSet::new();
        for (n, p) in &self.entries {
            if keep(n, p) {
                let role = if p.trainable { p.role } else { Role::Frozen };
                set.push(n.clone(), paramset_tensor(n, &p.tensor, role)?)?;
            }
        }
        Ok(set)
    }

    /// Casts every floating variable except those `keep` names to `kind` (e.g. bf16 weights
    /// with f32 SoRA gates).
    pub fn cast(&mut self, kind: Kind, mut keep: impl FnMut(&str) -> bool) -> Result<()> {
        self.kind = kind;
        tch::no_grad(|| -> Result<()> {
            for (n, p) in &mut self.entries {
                if !keep(n) && p.tensor.kind() != kind {
                    let src = p.tensor.f_to_kind(kind)?;
                    p.tensor.set_data(&src);
                }
            }
            Ok(())
        })
    }
}

/// SplitMix64 (Steele, Lea & Flood 2014), for seeded initialisation off libtorch's generator.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.unit();
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}
