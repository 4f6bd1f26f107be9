use std::collections::BTreeMap;

use covla_params::{ParamError, ParamSet, Tensor};

/// A strategy half's persistent state: named parameter sets and scalars.
///
/// It flattens into one parameter set (tensor `"{set}/{name}"`) plus string metadata, so a
/// checkpoint is one safetensors file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StrategyState {
    /// Named parameter sets (e.g. `z`, `u`, `xhat`, `momentum`).
    pub sets: BTreeMap<String, ParamSet>,
    /// Named scalars (e.g. `round`).
    pub scalars: BTreeMap<String, f64>,
}

const SCALAR_PREFIX: &str = "covla.scalar.";

impl StrategyState {
    /// Flattens into one parameter set and metadata.
    pub fn flatten(&self) -> Result<(ParamSet, BTreeMap<String, String>), ParamError> {
        let mut out = ParamSet::new();
        for (set_name, set) in &self.sets {
            for (n, t) in set.iter() {
                out.push(format!("{set_name}/{n}"), t.clone())?;
            }
        }
        let meta = self
            .scalars
            .iter()
            // `{:?}` prints the shortest representation that parses back to the same f64.
            .map(|(k, v)| (format!("{SCALAR_PREFIX}{k}"), format!("{v:?}")))
            .collect();
        Ok((out, meta))
    }

    /// Inverse of [`StrategyState::flatten`].
    pub fn unflatten(
        params: &ParamSet,
        meta: &BTreeMap<String, String>,
    ) -> Result<Self, ParamError> {
        let mut sets: BTreeMap<String, ParamSet> = BTreeMap::new();
        for (n, t) in params.iter() {
            let (set_name, name) = n.split_once('/').ok_or_else(|| ParamError::Layout {
                context: " in strategy state".into(),
                details: format!("tensor `{n}` has no `set/` prefix"),
            })?;
            sets.entry(set_name.into()).or_default().push(name, Tensor::clone(t))?;
        }
        let mut scalars = BTreeMap::new();
        for (k, v) in meta {
            if let Some(k) = k.strip_prefix(SCALAR_PREFIX) {
                let x: f64 = v.parse().map_err(|_| ParamError::Layout {
                    context: " in strategy state".into(),
                    details: format!("scalar `{k}` = `{v}` is not a number"),
                })?;
                scalars.insert(k.into(), x);
            }
        }
        Ok(Self { sets, scalars })
    }

    pub(crate) fn set(&self, name: &str) -> Result<&ParamSet, crate::FedError> {
        self.sets
            .get(name)
            .ok_or_else(|| crate::FedError::Protocol(format!("state lacks parameter set `{name}`")))
    }

    pub(crate) fn scalar(&self, name: &str) -> Result<f64, crate::FedError> {
        self.scalars
            .get(name)
            .copied()
            .ok_or_else(|| crate::FedError::Protocol(format!("state lacks scalar `{name}`")))
    }
}
