//! Forward parity with LeRobot 0.6.1 on the tiny fixture: every stored intermediate, the loss,
//! per-element and per-sample losses, and sampled actions with and without the prefix cache.
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use tch::Kind;

const TOL: f64 = 1e-6;

#[test]
fn forward_intermediates_and_loss_match_lerobot() {
    let p = policy();
    let inp = read("inputs.safetensors");
    let out = read("outputs.safetensors");
    let batch = batch(&inp);
    let (images, masks) = p.prepare_images(&batch).unwrap();
    for i in 0..2 {
        assert_close(&format!("prep_image_{i}"), &images[i], &out[&format!("prep_image_{i}")], TOL);
        let m = masks[i].to_kind(Kind::Uint8);
        assert!(m.equal(&out[&format!("prep_image_mask_{i}")]));
        let emb = p.model.vlm_with_expert.embed_image(&images[i]).unwrap();
        assert_close(&format!("img_emb_{i}"), &emb, &out[&format!("img_emb_{i}")], TOL);
    }
    assert_close("prep_state", &p.prepare_state(&batch).unwrap(), &out["prep_state"], 0.0);
    assert_close("prep_actions", &p.prepare_action(&batch).unwrap(), &out["prep_actions"], 0.0);

    let r = tch::no_grad(|| {
        p.forward(&batch, Some(&inp["noise_train"]), Some(&inp["time_train"])).unwrap()
    });
    let o = &r.outputs;
    assert_close("prefix_embs", &o.prefix.embs, &out["prefix_embs"], TOL);
    assert!(o.prefix.pad_masks.to_kind(Kind::Uint8).equal(&out["prefix_pad_masks"]));
    assert!(o.prefix.att_masks.to_kind(Kind::Uint8).equal(&out["prefix_att_masks"]));
    assert!(o.att_2d_masks.to_kind(Kind::Uint8).equal(&out["att_2d_masks"]));
    assert!(o.position_ids.equal(&out["position_ids"]));
    assert_close("x_t_train", &o.x_t, &out["x_t_train"], TOL);
    assert_close("u_t_train", &o.u_t, &out["u_t_train"], TOL);
    assert_close("suffix_embs", &o.suffix_embs, &out["suffix_embs"], TOL);
    // Padded prefix rows attend uniformly to garbage in LeRobot too; compare valid rows only.
    let valid = out["prefix_pad_masks"].to_kind(Kind::Float).unsqueeze(-1);
    // Training runs images and language as a prefill; the joint pass (sampling without the
    // cache) must give LeRobot's outputs too.
    let (prefix_out, joint_suffix_out) = p
        .model
        .vlm_with_expert
        .forward(&o.att_2d_masks, &o.position_ids, &o.prefix.embs, &o.suffix_embs)
        .unwrap();
    assert_close("prefix_out", &(&prefix_out * &valid), &(&out["prefix_out"] * &valid), TOL);
    assert_close("suffix_out (joint)", &joint_suffix_out, &out["suffix_out"], TOL);
    assert_close("suffix_out", &o.suffix_out, &out["suffix_out"], TOL);
    assert_close("v_t_train", &o.v_t, &out["v_t_train"], TOL);
    assert_close("losses_elementwise", &o.losses, &out["losses_elementwise"], TOL);
    assert_close("loss", &r.loss.reshape([1]), &out["loss"], TOL);
    assert_close("loss_per_sample", &r.per_sample, &out["loss_per_sample"], TOL);
    let loss = r.loss.double_value(&[]);
    assert!((loss - 2.0883257389068604).abs() < 1e-5, "loss {loss}");
}

#[test]
fn sampled_actions_match_lerobot_with_and_without_cache() {
    let p = policy();
    let inp = read("inputs.safetensors");
    let out = read("outputs.safetensors");
    let batch = batch(&inp);
    let obs = p.observation(&batch).unwrap();
    let noise = &inp["noise_sample"];
    let mut steps = Vec::new();
    let nocache =
        p.model.sample_actions(&obs, noise, false, |_, v| steps.push(v.shallow_clone())).unwrap();
    for (i, v) in steps.iter().enumerate() {
        assert_close(
            &format!("euler_v_step{i}_nocache"),
            v,
            &out[&format!("euler_v_step{i}_nocache")],
            TOL,
        );
    }
    assert_close(
        "sampled_actions_padded_nocache",
        &nocache,
        &out["sampled_actions_padded_nocache"],
        TOL,
    );
    let cached = p.sample_actions(&batch, Some(noise), true).unwrap();
    assert_close("sampled_actions_padded", &cached, &out["sampled_actions_padded"], TOL);
    let chunk = p.predict_action_chunk(&batch, Some(noise)).unwrap();
    assert_close("predict_action_chunk", &chunk, &out["predict_action_chunk"], TOL);
}
