//! A synchronous in-process federation: the smallest runner of the strategy halves, used by the
//! convex experiments and the tests. Clients run one after another, so results are deterministic.

use rand::{SeedableRng, rngs::StdRng, seq::index::sample};

use crate::{
    AggregateReport, ClientInfo, ClientStrategy, FedError, LocalTrainer, ParamSet, ServerStrategy,
    StrategyConfig,
};

/// A server, its clients and their trainers in one process.
pub struct Federation {
    /// Server half.
    pub server: Box<dyn ServerStrategy>,
    /// Client halves, by index.
    pub clients: Vec<Box<dyn ClientStrategy>>,
    /// Local trainers, by index.
    pub trainers: Vec<Box<dyn LocalTrainer>>,
}

impl Federation {
    /// Builds `config` over `trainers`, every client starting from `init`.
    pub fn new(
        config: &StrategyConfig,
        init: &ParamSet,
        trainers: Vec<Box<dyn LocalTrainer>>,
    ) -> Result<Self, FedError> {
        let infos: Vec<ClientInfo> =
            trainers.iter().map(|t| ClientInfo { num_samples: t.num_samples() }).collect();
        let server = config.server(init, &infos)?;
        let clients = (0..trainers.len()).map(|i| config.client(i)).collect::<Result<_, _>>()?;
        Ok(Self { server, clients, trainers })
    }

    /// One round with the given participants, `steps` local steps each.
    pub fn round(
        &mut self,
        participants: &[usize],
        steps: usize,
    ) -> Result<AggregateReport, FedError> {
        let mut uploads = Vec::with_capacity(participants.len());
        for &i in participants {
            let at = |source: FedError| FedError::AtClient { client: i, source: Box::new(source) };
            let bc = self.server.broadcast(i)?;
            let (client, trainer) = match (self.clients.get_mut(i), self.trainers.get_mut(i)) {
                (Some(c), Some(t)) => (c, t),
                _ => return Err(FedError::Protocol(format!("no client {i}"))),
            };
            let up = client.run_round(&bc, trainer.as_mut(), steps).map_err(at)?;
            uploads.push((i, up));
        }
        self.server.aggregate(uploads)
    }

    /// One round with every client.
    pub fn full_round(&mut self, steps: usize) -> Result<AggregateReport, FedError> {
        let all: Vec<usize> = (0..self.clients.len()).collect();
        self.round(&all, steps)
    }
}

/// Seeded choice of `ceil(fraction·n)` distinct clients (at least one), sorted.
pub fn sample_participants(n: usize, fraction: f64, rng: &mut StdRng) -> Vec<usize> {
    let k = ((fraction * n as f64).ceil() as usize).clamp(1, n.max(1));
    let mut v = sample(rng, n, k).into_vec();
    v.sort_unstable();
    v
}

/// A seeded generator for participation draws.
pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}
