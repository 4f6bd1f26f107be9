//! A LeRobot dataset's features mapped onto a pretrained SmolVLA's or X-VLA's, as LeRobot
//! fine-tunes one:
//!
//! - each dataset camera, renamed through the rename map (`observation.images.image` ->
//!   `observation.images.camera1`), must be one of the policy's cameras; it keeps the
//!   policy's order and takes the dataset's (C, H, W) (the model resizes with padding to
//!   `resize_imgs_with_padding` anyway);
//! - the policy's cameras the dataset lacks stay in its inputs (LeRobot keeps a pretrained
//!   policy's `input_features`) and `empty_cameras` is raised to cover them, so the model
//!   sees them as LeRobot's empty cameras (−1 images, masked out of attention); X-VLA gives a
//!   missing view zero features and a false mask by itself;
//! - `observation.state` and `action` take the dataset's widths, which must fit
//!   `max_state_dim` / `max_action_dim` (the model zero-pads them);
//! - a rename map entry naming no dataset camera, two cameras renamed onto one, or a camera
//!   with no place in the policy is refused with the feature named.
//!
//! None of this changes a weight's shape, so the pretrained weights load unchanged.

use std::collections::BTreeMap;

use covla_data::meta::{Info, Stats};

use crate::smolvla::SmolVlaConfig;
use crate::smolvla::config::{Feature, Ordered};
use crate::smolvla::policy::{ACTION, OBS_STATE};
use crate::{PolicyError, Result};

/// Dataset feature key -> policy feature key (LeRobot's `rename_map`).
pub type RenameMap = BTreeMap<String, String>;

fn refuse(m: String) -> PolicyError {
    PolicyError::Config(m)
}

/// A policy config whose features a dataset's can replace.
pub trait DatasetFeatures: Clone {
    /// Input features in config order.
    fn inputs(&self) -> &Ordered<Feature>;
    /// Output features.
    fn outputs(&self) -> &Ordered<Feature>;
    /// Sets both, with `missing` of the policy's cameras absent from the dataset.
    fn set_features(&mut self, inputs: Ordered<Feature>, outputs: Ordered<Feature>, missing: usize);
    /// Widest state the model takes.
    fn max_state_dim(&self) -> i64;
    /// Widest action the model predicts.
    fn max_action_dim(&self) -> i64;
}

impl DatasetFeatures for SmolVlaConfig {
    fn inputs(&self) -> &Ordered<Feature> {
        &self.input_features
    }

    fn outputs(&self) -> &Ordered<Feature> {
        &self.output_features
    }

    fn set_features(
        &mut self,
        inputs: Ordered<Feature>,
        outputs: Ordered<Feature>,
        missing: usize,
    ) {
        self.input_features = inputs;
        self.output_features = outputs;
        self.empty_cameras = self.empty_cameras.max(missing);
    }

    fn max_state_dim(&self) -> i64 {
        self.max_state_dim
    }

    fn max_action_dim(&self) -> i64 {
        self.max_action_dim
    }
}

impl DatasetFeatures for crate::xvla::XVlaConfig {
    fn inputs(&self) -> &Ordered<Feature> {
        &self.input_features
    }

    fn outputs(&self) -> &Ordered<Feature> {
        &self.output_features
    }

    /// A missing view stays in the inputs: X-VLA pads it with zero features, masked.
    fn set_features(&mut self, inputs: Ordered<Feature>, outputs: Ordered<Feature>, _: usize) {
        self.input_features = inputs;
        self.output_features = outputs;
    }

    fn max_state_dim(&self) -> i64 {
        self.max_state_dim
    }

    fn max_action_dim(&self) -> i64 {
        self.max_action_dim
    }
}

/// `config` with the dataset `info`'s features mapped onto it (see the module docs);
/// `origin` names the dataset in errors.
pub fn fit_to_dataset<C: DatasetFeatures>(
    config: &C,
    info: &Info,
    rename: &RenameMap,
    origin: &str,
) -> Result<C> {
    let cameras = info.camera_keys();
    for k in rename.keys() {
        if !info.features.contains_key(k) {
            return Err(refuse(format!(
                "rename_map names `{k}`, which {origin} does not have (its cameras: {cameras:?})"
            )));
        }
    }
    let policy_cams = config.inputs().keys_of_type("VISUAL");
    let mut provided: BTreeMap<String, Feature> = BTreeMap::new();
    for key in &cameras {
        let target = rename.get(key).unwrap_or(key);
        if !policy_cams.contains(target) {
            return Err(refuse(format!(
                "{origin}: camera `{key}`{} is not one of the policy's cameras {policy_cams:?}; \
                 map it onto one with the rename map (model.rename_map)",
                if target == key { String::new() } else { format!(" (renamed `{target}`)") }
            )));
        }
        let (c, h, w) = info.features[key]
            .chw()
            .ok_or_else(|| refuse(format!("{origin}: camera `{key}` has no (H, W, C) shape")))?;
        if c != 3 {
            return Err(refuse(format!("{origin}: camera `{key}` has {c} channels, not 3")));
        }
        let f = Feature { kind: "VISUAL".into(), shape: vec![c, h, w] };
        if provided.insert(target.clone(), f).is_some() {
            return Err(refuse(format!(
                "{origin}: two cameras are renamed onto `{target}`; each policy camera takes one"
            )));
        }
    }
    if provided.is_empty() {
        return Err(refuse(format!("{origin} has no camera for the policy's {policy_cams:?}")));
    }
    let width = |key: &str| -> Result<usize> {
        let f = info
            .features
            .get(key)
            .ok_or_else(|| refuse(format!("{origin} has no `{key}` feature")))?;
        match f.shape.as_slice() {
            [d] if *d > 0 => Ok(*d),
            s => Err(refuse(format!("{origin}: `{key}` has shape {s:?}, not one positive width"))),
        }
    };
    let mut out = config.clone();
    let mut inputs = Vec::new();
    let mut missing = 0;
    for (key, f) in &config.inputs().0 {
        if f.kind == "VISUAL" {
            match provided.get(key) {
                Some(p) => inputs.push((key.clone(), p.clone())),
                None => {
                    missing += 1;
                    inputs.push((key.clone(), f.clone()));
                }
            }
        } else if key == OBS_STATE {
            let d = width(OBS_STATE)?;
            if d as i64 > config.max_state_dim() {
                return Err(refuse(format!(
                    "{origin}: `{OBS_STATE}` has {d} values, more than the policy's \
                     max_state_dim {}",
                    config.max_state_dim()
                )));
            }
            inputs.push((key.clone(), Feature { kind: f.kind.clone(), shape: vec![d] }));
        } else {
            inputs.push((key.clone(), f.clone()));
        }
    }
    let a = width(ACTION)?;
    if a as i64 > config.max_action_dim() {
        return Err(refuse(format!(
            "{origin}: `{ACTION}` has {a} values, more than the policy's max_action_dim {}",
            config.max_action_dim()
        )));
    }
    let outputs = Ordered(
        config
            .outputs()
            .0
            .iter()
            .map(|(k, f)| {
                let f = if k == ACTION {
                    Feature { kind: f.kind.clone(), shape: vec![a] }
                } else {
                    f.clone()
                };
                (k.clone(), f)
            })
            .collect(),
    );
    out.set_features(Ordered(inputs), outputs, missing);
    Ok(out)
}

/// `stats` with every renamed feature under its policy key (processors are keyed as the
/// policy's features).
pub fn rename_stats(stats: &Stats, rename: &RenameMap) -> Stats {
    stats.iter().map(|(k, v)| (rename.get(k).unwrap_or(k).clone(), v.clone())).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::smolvla::presets::{PresetFeatures, smolvla_base};

    fn info(cams: &[(&str, usize, usize)], state: usize, action: usize) -> Info {
        let mut features = serde_json::Map::new();
        for (k, h, w) in cams {
            features.insert(
                (*k).into(),
                serde_json::json!({"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}),
            );
        }
        features.insert(
            "observation.state".into(),
            serde_json::json!({"dtype": "float32", "shape": [state], "names": null}),
        );
        features.insert(
            "action".into(),
            serde_json::json!({"dtype": "float32", "shape": [action], "names": null}),
        );
        let doc = serde_json::json!({
            "codebase_version": "v3.0", "robot_type": null, "total_episodes": 1, "total_frames": 1,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500, "fps": 10, "splits": {"train": "0:1"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features,
        });
        Info::from_json(std::path::Path::new("test/meta/info.json"), doc).unwrap()
    }

    fn base() -> SmolVlaConfig {
        smolvla_base(&PresetFeatures::smolvla_base(), Some(1)).unwrap().0
    }

    #[test]
    fn renamed_cameras_fill_the_policy_and_the_rest_are_empty() {
        let ds = info(
            &[("observation.images.image", 48, 64), ("observation.images.wrist", 32, 32)],
            8,
            7,
        );
        let rename = RenameMap::from([
            ("observation.images.image".into(), "observation.images.camera1".into()),
            ("observation.images.wrist".into(), "observation.images.camera2".into()),
        ]);
        let c = fit_to_dataset(&base(), &ds, &rename, "ds").unwrap();
        assert_eq!(
            c.image_features(),
            [
                "observation.images.camera1",
                "observation.images.camera2",
                "observation.images.camera3"
            ]
        );
        assert_eq!(c.input_features.get("observation.images.camera1").unwrap().shape, [3, 48, 64]);
        assert_eq!(c.input_features.get("observation.state").unwrap().shape, [8]);
        assert_eq!(c.action_dim().unwrap(), 7);
        assert_eq!(c.empty_cameras, 1);
        // Nothing that shapes a weight changed.
        assert_eq!((c.max_state_dim, c.max_action_dim, c.chunk_size), (32, 32, 50));
    }

    #[test]
    fn unmappable_features_are_refused_by_name() {
        let ds = info(&[("observation.images.image", 48, 64)], 8, 7);
        let e = fit_to_dataset(&base(), &ds, &RenameMap::new(), "ds").unwrap_err().to_string();
        assert!(e.contains("observation.images.image") && e.contains("rename"), "{e}");
        let r = RenameMap::from([(
            "observation.images.nope".into(),
            "observation.images.camera1".into(),
        )]);
        let e = fit_to_dataset(&base(), &ds, &r, "ds").unwrap_err().to_string();
        assert!(e.contains("observation.images.nope"), "{e}");
        let two = info(&[("a.img", 8, 8), ("b.img", 8, 8)], 8, 7);
        let r = RenameMap::from([
            ("a.img".into(), "observation.images.camera1".into()),
            ("b.img".into(), "observation.images.camera1".into()),
        ]);
        let e = fit_to_dataset(&base(), &two, &r, "ds").unwrap_err().to_string();
        assert!(e.contains("two cameras"), "{e}");
        let ok = RenameMap::from([(
            "observation.images.image".into(),
            "observation.images.camera1".into(),
        )]);
        let wide = info(&[("observation.images.image", 48, 64)], 40, 7);
        let e = fit_to_dataset(&base(), &wide, &ok, "ds").unwrap_err().to_string();
        assert!(e.contains("observation.state") && e.contains("max_state_dim"), "{e}");
        let wide = info(&[("observation.images.image", 48, 64)], 8, 33);
        let e = fit_to_dataset(&base(), &wide, &ok, "ds").unwrap_err().to_string();
        assert!(e.contains("`action`") && e.contains("max_action_dim"), "{e}");
    }
}
