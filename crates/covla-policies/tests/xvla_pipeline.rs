//! A trained covla X-VLA folder through the runner, against LeRobot 0.6.1's own saved
//! processors on the same raw observation (tests/data/xvla_pipeline, made by
//! `scripts/goldens/regenerate.py xvla-pipeline`): the tokenizer step (no newline rule, padded
//! to 64), image to float, ImageNet normalisation, domain id, the state normaliser, then
//! sampling from the given x1 and the action unnormaliser.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use common::assert_close;
use covla_policies::nn::Device;
use covla_policies::runner::{PolicyRunner, RawImage, RawQuery};
use covla_policies::vla::{VlaPolicy, load_policy_dir};
use tch::{Kind, Tensor};

/// The task the golden was made with (`xvla-pipeline --task`).
const TASK: &str = "put the red block in the bowl";

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla_pipeline")
}

fn golden() -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(dir().join("pipeline.safetensors")).unwrap().into_iter().collect()
}

fn runner() -> PolicyRunner {
    let loaded = load_policy_dir(&dir().join("policy"), Device::Cpu).unwrap();
    assert!(matches!(loaded.policy, VlaPolicy::XVla(_)));
    PolicyRunner::new(loaded.policy, loaded.tokenizer)
        .unwrap()
        .with_processors(loaded.processors.unwrap())
        .with_steps(loaded.steps)
}

/// One camera image of one observation: key, height, width, HWC bytes.
type Camera = (String, i64, i64, Vec<u8>);

#[test]
fn raw_observations_are_processed_and_acted_on_as_lerobot_does() {
    let g = golden();
    let runner = runner();
    let cams = runner.policy.image_features();
    let b = g["raw.observation.state"].size()[0] as usize;
    let mut images: Vec<Vec<Camera>> = vec![Vec::new(); b];
    for key in &cams {
        let t = &g[&format!("raw.{key}")];
        let [_, h, w, _] = t.size()[..] else { panic!("{key}: not BHWC") };
        for (i, per) in images.iter_mut().enumerate() {
            let bytes = Vec::<u8>::try_from(t.get(i as i64).flatten(0, -1)).unwrap();
            per.push((key.clone(), h, w, bytes));
        }
    }
    let raw: Vec<Vec<RawImage<'_>>> = images
        .iter()
        .map(|per| {
            per.iter()
                .map(|(k, h, w, d)| RawImage {
                    key: k,
                    height: *h as usize,
                    width: *w as usize,
                    data: d,
                })
                .collect()
        })
        .collect();
    let states: Vec<Vec<f32>> = (0..b)
        .map(|i| Vec::<f32>::try_from(g["raw.observation.state"].get(i as i64)).unwrap())
        .collect();
    let queries: Vec<RawQuery<'_>> = (0..b)
        .map(|i| RawQuery { slot: i, images: &raw[i], state: &states[i], instruction: TASK })
        .collect();
    let batch = runner.batch_raw(&queries).unwrap();
    let mut compared = 0;
    for (key, want) in &g {
        let Some(name) = key.strip_prefix("pre.") else { continue };
        let got = batch.get(name).unwrap_or_else(|| panic!("covla's batch lacks `{name}`"));
        if want.kind() == Kind::Float {
            assert_close(name, got, want, 1e-6);
        } else {
            let got = got.to_kind(Kind::Int64);
            assert_eq!(got, want.to_kind(Kind::Int64), "`{name}` differs");
        }
        compared += 1;
    }
    assert_eq!(compared, cams.len() + 4, "tokens, mask, state, domain id and every camera");
    let chunk = runner.policy.predict_action_chunk(&batch, Some(&g["x1"])).unwrap();
    let actions = runner.unnormalizer.as_ref().unwrap().unnormalize_action(&chunk).unwrap();
    assert_close("actions", &actions, &g["actions"], 1e-5);
}

#[test]
fn the_folder_names_its_own_tokenizer_and_xvla_steps() {
    let r = runner();
    assert_eq!(r.steps, covla_policies::processor::ModelSteps::XVla { domain_id: 0 });
    assert_eq!(r.tokenizer.max_length(), 64);
    // X-VLA has no newline step: the same task tokenises to the same ids with or without it
    // only if the rule is off ("\n" is a word of the tabletop vocabulary).
    let (a, _) = r.tokenizer.tokenize(&[TASK]).unwrap();
    let (b, _) = r.tokenizer.tokenize(&[&format!("{TASK}\n")]).unwrap();
    assert_ne!(a, b);
}
