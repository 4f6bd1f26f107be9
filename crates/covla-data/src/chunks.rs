//! Delta timestamps: observation steps and action chunks with `*_is_pad`, as LeRobot builds them.

use std::collections::BTreeMap;

use crate::error::{DataError, Result};

/// Per feature key, offsets in seconds relative to the current frame.
pub type DeltaTimestamps = BTreeMap<String, Vec<f64>>;

/// Per feature key, offsets in frames.
pub type DeltaIndices = BTreeMap<String, Vec<i64>>;

/// The delta indices a policy asks for (`observation_delta_indices`, `action_delta_indices`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PolicyDeltas {
    /// Offsets for every `observation.*` key; None means no time axis.
    pub observation: Option<Vec<i64>>,
    /// Offsets for `action`.
    pub action: Option<Vec<i64>>,
}

impl PolicyDeltas {
    /// SmolVLA: observations `[0]`, actions `0..chunk_size` (50 by default).
    pub fn smolvla(chunk_size: usize) -> Self {
        Self { observation: Some(vec![0]), action: Some((0..chunk_size as i64).collect()) }
    }

    /// X-VLA: no observation deltas, actions `0..chunk_size` (32 by default).
    pub fn xvla(chunk_size: usize) -> Self {
        Self { observation: None, action: Some((0..chunk_size as i64).collect()) }
    }

    /// `factory.resolve_delta_timestamps`: `i / fps` for `action` and each `observation.*` feature.
    pub fn resolve<'a>(
        &self,
        features: impl IntoIterator<Item = &'a String>,
        fps: f64,
    ) -> DeltaTimestamps {
        let mut out = DeltaTimestamps::new();
        for key in features {
            if key == "action"
                && let Some(a) = &self.action
            {
                out.insert(key.clone(), a.iter().map(|&i| i as f64 / fps).collect());
            }
            if key.starts_with("observation.")
                && let Some(o) = &self.observation
            {
                out.insert(key.clone(), o.iter().map(|&i| i as f64 / fps).collect());
            }
        }
        out
    }
}

/// `check_delta_timestamps`: every offset must be a multiple of `1/fps` within `tolerance_s`.
pub fn check_delta_timestamps(dt: &DeltaTimestamps, fps: f64, tolerance_s: f64) -> Result<()> {
    for (key, ts) in dt {
        let bad: Vec<f64> = ts
            .iter()
            .copied()
            .filter(|t| ((t * fps) - (t * fps).round()).abs() / fps > tolerance_s)
            .collect();
        if !bad.is_empty() {
            return Err(DataError::InvalidArgument(format!(
                "delta timestamps of `{key}` are not multiples of 1/fps = {} s within {tolerance_s} s: {bad:?}",
                1.0 / fps
            )));
        }
    }
    Ok(())
}

/// `get_delta_indices`: `round(d * fps)` per offset.
pub fn delta_indices(dt: &DeltaTimestamps, fps: f64) -> DeltaIndices {
    dt.iter()
        .map(|(k, ts)| {
            (k.clone(), ts.iter().map(|t| crate::video::round_half_even(t * fps) as i64).collect())
        })
        .collect()
}

/// Rows queried for item `idx` of an episode with rows `[from, to)`: `clamp(idx + d, from, to - 1)`,
/// and `is_pad[j] = idx + d_j < from || idx + d_j >= to`.
pub fn delta_window(idx: usize, deltas: &[i64], from: usize, to: usize) -> (Vec<usize>, Vec<bool>) {
    let (i, lo, hi) = (idx as i64, from as i64, to as i64 - 1);
    deltas
        .iter()
        .map(|&d| {
            let q = i + d;
            (q.clamp(lo, hi.max(lo)) as usize, q < lo || q > hi)
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_pads_past_episode_end() {
        // Item 3 of an episode [0, 5) with deltas 0..4: rows 3, 4, 4, 4 and pad F F T T.
        let (rows, pad) = delta_window(3, &[0, 1, 2, 3], 0, 5);
        assert_eq!(rows, vec![3, 4, 4, 4]);
        assert_eq!(pad, vec![false, false, true, true]);
        let (rows, pad) = delta_window(12, &[-2, -1, 0], 12, 20);
        assert_eq!(rows, vec![12, 12, 12]);
        assert_eq!(pad, vec![true, true, false]);
    }

    #[test]
    fn delta_timestamps_must_be_on_the_frame_grid() {
        let mut dt = DeltaTimestamps::new();
        dt.insert("action".into(), vec![0.0, 0.1, 0.2]);
        assert!(check_delta_timestamps(&dt, 10.0, 1e-4).is_ok());
        assert_eq!(delta_indices(&dt, 10.0)["action"], vec![0, 1, 2]);
        dt.insert("action".into(), vec![0.05]);
        assert!(check_delta_timestamps(&dt, 10.0, 1e-4).is_err());
    }

    #[test]
    fn smolvla_resolves_observation_and_action_keys() {
        let keys: Vec<String> =
            ["action", "observation.state", "observation.images.top", "timestamp"]
                .map(String::from)
                .to_vec();
        let dt = PolicyDeltas::smolvla(50).resolve(&keys, 10.0);
        assert_eq!(dt["action"].len(), 50);
        assert_eq!(dt["observation.state"], vec![0.0]);
        assert!(!dt.contains_key("timestamp"));
        assert!(!PolicyDeltas::xvla(32).resolve(&keys, 10.0).contains_key("observation.state"));
    }
}
