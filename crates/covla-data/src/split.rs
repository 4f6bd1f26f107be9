//! Splitting episodes into federated clients: by task, i.i.d., Dirichlet(beta) over tasks, by
//! source dataset; with a held-out set of episodes per client for open-loop evaluation.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Gamma};

use crate::error::{DataError, Result};
use crate::meta::DatasetMeta;

/// One client's share of the data.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct ClientSplit {
    /// Client number, 0-based.
    pub client: usize,
    /// Which dataset (position in the list given to the split) the episodes come from.
    pub source: usize,
    /// A readable label (task string, dataset name, "iid-3" ...).
    pub label: String,
    /// Training episodes (episode indices), sorted.
    pub train: Vec<usize>,
    /// Held-out episodes for open-loop evaluation, sorted.
    pub heldout: Vec<usize>,
}

/// The task of each episode: its first task string mapped to its task_index.
fn episode_tasks(meta: &DatasetMeta) -> Result<Vec<i64>> {
    let by_name: BTreeMap<&str, i64> = meta.tasks.iter().map(|(i, t)| (t.as_str(), *i)).collect();
    meta.episodes
        .iter()
        .map(|ep| {
            let t = ep.tasks.first().ok_or_else(|| {
                DataError::Inconsistent(format!("episode {} has no task", ep.episode_index))
            })?;
            by_name.get(t.as_str()).copied().ok_or_else(|| {
                DataError::Inconsistent(format!(
                    "episode {} has task `{t}` missing from tasks",
                    ep.episode_index
                ))
            })
        })
        .collect()
}

/// LIBERO style: one client per task, holding the episodes of that task (ordered by task_index).
pub fn by_task(meta: &DatasetMeta) -> Result<Vec<(String, Vec<usize>)>> {
    let tasks = episode_tasks(meta)?;
    let mut groups: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (e, t) in tasks.iter().enumerate() {
        groups.entry(*t).or_default().push(e);
    }
    Ok(groups.into_iter().map(|(t, eps)| (meta.tasks[&t].clone(), eps)).collect())
}

/// I.i.d. by episode: a seeded shuffle dealt round-robin to `num_clients`.
pub fn iid(num_episodes: usize, num_clients: usize, seed: u64) -> Result<Vec<Vec<usize>>> {
    if num_clients == 0 || num_clients > num_episodes {
        return Err(DataError::InvalidArgument(format!(
            "cannot deal {num_episodes} episodes to {num_clients} clients"
        )));
    }
    let mut eps: Vec<usize> = (0..num_episodes).collect();
    eps.shuffle(&mut StdRng::seed_from_u64(seed));
    let mut out = vec![Vec::new(); num_clients];
    for (i, e) in eps.into_iter().enumerate() {
        out[i % num_clients].push(e);
    }
    out.iter_mut().for_each(|v| v.sort_unstable());
    Ok(out)
}

/// Dirichlet(beta) label skew over tasks: for each task, client shares ~ Dir(beta, ..., beta) and
/// its shuffled episodes are cut by the cumulative shares. Redrawn (up to 1000 times) until
/// every client has at least one episode. Small beta: each client sees few tasks.
pub fn dirichlet(
    meta: &DatasetMeta,
    num_clients: usize,
    beta: f64,
    seed: u64,
) -> Result<Vec<Vec<usize>>> {
    if num_clients == 0 || num_clients > meta.episodes.len() || beta <= 0.0 || !beta.is_finite() {
        return Err(DataError::InvalidArgument(format!(
            "Dirichlet split needs 1 <= clients ({num_clients}) <= episodes ({}) and beta > 0 (got {beta})",
            meta.episodes.len()
        )));
    }
    let tasks = episode_tasks(meta)?;
    let mut groups: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (e, t) in tasks.iter().enumerate() {
        groups.entry(*t).or_default().push(e);
    }
    let gamma = Gamma::new(beta, 1.0)
        .map_err(|e| DataError::InvalidArgument(format!("beta {beta}: {e}")))?;
    let mut rng = StdRng::seed_from_u64(seed);
    for _ in 0..1000 {
        let mut out = vec![Vec::new(); num_clients];
        for eps in groups.values() {
            let mut eps = eps.clone();
            eps.shuffle(&mut rng);
            let mut p: Vec<f64> = (0..num_clients).map(|_| gamma.sample(&mut rng)).collect();
            let s: f64 = p.iter().sum();
            if s <= 0.0 {
                continue;
            }
            p.iter_mut().for_each(|x| *x /= s);
            let n = eps.len();
            let mut start = 0usize;
            let mut acc = 0.0;
            for (c, share) in p.iter().enumerate() {
                acc += share;
                let end = if c + 1 == num_clients {
                    n
                } else {
                    ((acc * n as f64).round() as usize).min(n)
                };
                out[c].extend_from_slice(&eps[start..end.max(start)]);
                start = end.max(start);
            }
        }
        if out.iter().all(|v| !v.is_empty()) {
            out.iter_mut().for_each(|v| v.sort_unstable());
            return Ok(out);
        }
    }
    Err(DataError::InvalidArgument(format!(
        "Dirichlet(beta={beta}) left a client empty in 1000 draws; use fewer clients or a larger beta"
    )))
}

/// Splits each client's episodes into training and held-out: `round(fraction * n)` episodes,
/// at least one when the client has two or more, chosen by a seeded shuffle.
pub fn with_heldout(
    parts: Vec<(usize, String, Vec<usize>)>,
    heldout_fraction: f64,
    seed: u64,
) -> Result<Vec<ClientSplit>> {
    if !(0.0..1.0).contains(&heldout_fraction) {
        return Err(DataError::InvalidArgument(format!(
            "held-out fraction must be in [0, 1), got {heldout_fraction}"
        )));
    }
    let mut out = Vec::with_capacity(parts.len());
    for (client, (source, label, mut eps)) in parts.into_iter().enumerate() {
        let n = eps.len();
        let mut k = (heldout_fraction * n as f64).round() as usize;
        if heldout_fraction > 0.0 && n >= 2 {
            k = k.clamp(1, n - 1);
        } else {
            k = k.min(n.saturating_sub(1));
        }
        eps.shuffle(&mut StdRng::seed_from_u64(
            seed ^ (client as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
        ));
        let mut heldout = eps[..k].to_vec();
        let mut train = eps[k..].to_vec();
        heldout.sort_unstable();
        train.sort_unstable();
        out.push(ClientSplit { client, source, label, train, heldout });
    }
    Ok(out)
}

/// How to split.
#[derive(Debug, Clone, PartialEq)]
pub enum SplitStrategy {
    /// One client per task.
    ByTask,
    /// I.i.d. by episode into this many clients.
    Iid {
        /// Clients.
        clients: usize,
    },
    /// Dirichlet(beta) over tasks.
    Dirichlet {
        /// Clients.
        clients: usize,
        /// Concentration.
        beta: f64,
    },
    /// One client per dataset (all its episodes).
    BySource,
}

/// Splits one or more datasets into clients. With [`SplitStrategy::BySource`] each dataset is a
/// client; the other strategies split each dataset separately and list the clients in order.
pub fn split(
    datasets: &[&DatasetMeta],
    strategy: &SplitStrategy,
    heldout_fraction: f64,
    seed: u64,
) -> Result<Vec<ClientSplit>> {
    let mut parts = Vec::new();
    for (s, meta) in datasets.iter().enumerate() {
        let name = meta
            .root
            .file_name()
            .map_or_else(|| format!("dataset-{s}"), |n| n.to_string_lossy().into_owned());
        match strategy {
            SplitStrategy::BySource => parts.push((s, name, (0..meta.episodes.len()).collect())),
            SplitStrategy::ByTask => {
                for (task, eps) in by_task(meta)? {
                    parts.push((s, task, eps));
                }
            }
            SplitStrategy::Iid { clients } => {
                for (c, eps) in iid(meta.episodes.len(), *clients, seed)?.into_iter().enumerate() {
                    parts.push((s, format!("{name}/iid-{c}"), eps));
                }
            }
            SplitStrategy::Dirichlet { clients, beta } => {
                for (c, eps) in dirichlet(meta, *clients, *beta, seed)?.into_iter().enumerate() {
                    parts.push((s, format!("{name}/dirichlet-{c}"), eps));
                }
            }
        }
    }
    with_heldout(parts, heldout_fraction, seed)
}

/// The largest width of each vector feature across datasets (the policy's max state/action dims
/// when mixing robots); use it as `pad_to` in the sampler.
pub fn max_dims(datasets: &[&DatasetMeta], keys: &[&str]) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    for meta in datasets {
        for &k in keys {
            if let Some(f) = meta.info.features.get(k) {
                let w = f.shape.last().copied().unwrap_or(1);
                let e = out.entry(k.to_string()).or_insert(0);
                *e = (*e).max(w);
            }
        }
    }
    out
}

/// Zero-pads (or keeps) the last axis of a row-major array to `target`.
pub fn pad_last_dim(
    shape: &[usize],
    values: &[f32],
    target: usize,
) -> Result<(Vec<usize>, Vec<f32>)> {
    let Some((&last, lead)) = shape.split_last() else {
        return Err(DataError::InvalidArgument("cannot pad a scalar".into()));
    };
    if last > target {
        return Err(DataError::InvalidArgument(format!(
            "last dim {last} exceeds the padded size {target}"
        )));
    }
    let rows: usize = lead.iter().product();
    let mut out = vec![0f32; rows * target];
    for r in 0..rows {
        out[r * target..r * target + last].copy_from_slice(&values[r * last..(r + 1) * last]);
    }
    let mut s = lead.to_vec();
    s.push(target);
    Ok((s, out))
}
