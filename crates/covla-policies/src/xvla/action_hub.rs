//! The action spaces of LeRobot's `action_hub.py`: model width, preprocessing of proprio and
//! noisy actions, loss terms (with their hard-coded weights) and postprocessing.

use crate::nn::Tensor;
use crate::{PolicyError, Result};

/// A registered action space.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ActionSpace {
    /// xyz, 6-D rotation and gripper for two arms (20): MSE ×500 / ×10, BCE grippers.
    Ee6d,
    /// Joints and grippers (14): MSE joints, 0.1·BCE grippers.
    Joint,
    /// As `ee6d` with MSE grippers ×10 and no preprocessing.
    AgibotEe6d,
    /// Seven Franka joints padded to 20.
    FrankaJoint7,
    /// Any width `real` padded to `max`.
    Auto {
        /// The dataset's action width.
        real: i64,
        /// The model's.
        max: i64,
    },
    /// Two SO-101 arms (12) padded to 20; MSE terms.
    So101Bimanual,
}

const EE6D_GRIPPERS: [i64; 2] = [9, 19];
const JOINT_GRIPPERS: [i64; 2] = [6, 13];
const SO101_GRIPPERS: [i64; 2] = [5, 11];

fn idx(t: &Tensor, channels: &[i64]) -> Result<Tensor> {
    let i = Tensor::f_from_slice(channels)?.f_to_device(t.device())?;
    Ok(t.f_index_select(-1, &i)?)
}

fn mse(pred: &Tensor, target: &Tensor, channels: &[i64]) -> Result<Tensor> {
    Ok(idx(pred, channels)?.f_mse_loss(&idx(target, channels)?, tch::Reduction::Mean)?)
}

fn mse_range(pred: &Tensor, target: &Tensor, start: i64, len: i64) -> Result<Tensor> {
    Ok(pred
        .f_narrow(-1, start, len)?
        .f_mse_loss(&target.f_narrow(-1, start, len)?, tch::Reduction::Mean)?)
}

/// Mean over `channels` of BCE-with-logits, each channel averaged over batch and time.
fn bce_mean(pred: &Tensor, target: &Tensor, channels: &[i64]) -> Result<Tensor> {
    let mut sum: Option<Tensor> = None;
    for &c in channels {
        let l = pred.f_select(-1, c)?.f_binary_cross_entropy_with_logits::<&Tensor>(
            &target.f_select(-1, c)?,
            None,
            None,
            tch::Reduction::Mean,
        )?;
        sum = Some(match sum {
            Some(s) => s.f_add(&l)?,
            None => l,
        });
    }
    let s = sum.ok_or_else(|| PolicyError::Config("no gripper channel".into()))?;
    Ok(s.f_div_scalar(channels.len() as f64)?)
}

/// Zeroes `channels` of the last axis (a copy).
fn zero_channels(t: &Tensor, channels: &[i64]) -> Result<Tensor> {
    let w = t.size().last().copied().unwrap_or(0);
    if let Some(&bad) = channels.iter().find(|&&c| c >= w) {
        return Err(PolicyError::Input(format!(
            "channel {bad} is out of range for a tensor of width {w} (is use_proprio / \
             max_state_dim right for this action space?)"
        )));
    }
    let i = Tensor::f_from_slice(channels)?.f_to_device(t.device())?;
    Ok(t.f_index_fill(-1, &i, 0.0)?)
}

fn pad_to(x: &Tensor, width: i64) -> Result<Tensor> {
    let w = x.size().last().copied().unwrap_or(0);
    if w >= width {
        return Ok(x.shallow_clone());
    }
    Ok(x.f_constant_pad_nd([0, width - w])?)
}

impl ActionSpace {
    /// `build_action_space(mode)`; `auto` takes the action feature's width (or max_action_dim).
    pub fn build(mode: &str, action_feature: Option<i64>, max_action_dim: i64) -> Result<Self> {
        Ok(match mode.to_lowercase().as_str() {
            "ee6d" => Self::Ee6d,
            "joint" => Self::Joint,
            "agibot_ee6d" => Self::AgibotEe6d,
            "franka_joint7" => Self::FrankaJoint7,
            "so101_bimanual" => Self::So101Bimanual,
            "auto" => {
                let real = action_feature.unwrap_or(max_action_dim);
                if real > max_action_dim || real < 1 {
                    return Err(PolicyError::Config(format!(
                        "auto action space: the action is {real} wide, max_action_dim {max_action_dim}"
                    )));
                }
                Self::Auto { real, max: max_action_dim }
            }
            other => {
                return Err(PolicyError::Config(format!(
                    "unknown action space `{other}` (available: {:?})",
                    super::config::ACTION_MODES
                )));
            }
        })
    }

    /// The model-facing width.
    pub fn dim_action(&self) -> i64 {
        match self {
            Self::Ee6d | Self::AgibotEe6d | Self::FrankaJoint7 | Self::So101Bimanual => 20,
            Self::Joint => 14,
            Self::Auto { max, .. } => *max,
        }
    }

    /// The robot-facing width `postprocess` returns.
    pub fn real_dim(&self) -> i64 {
        match self {
            Self::FrankaJoint7 => 7,
            Self::So101Bimanual => 12,
            Self::Auto { real, .. } => *real,
            _ => self.dim_action(),
        }
    }

    /// `_pad_to_model_dim` of the padding spaces: real width -> model width; any other width
    /// is refused (franka, so101) or first padded/trimmed to the real width (auto).
    fn pad_model(&self, x: &Tensor) -> Result<Tensor> {
        let w = x.size().last().copied().unwrap_or(0);
        let (real, model) = (self.real_dim(), self.dim_action());
        if w == model {
            return Ok(x.shallow_clone());
        }
        match self {
            Self::Auto { .. } => {
                let x = if w < real { pad_to(x, real)? } else { x.f_narrow(-1, 0, real)? };
                pad_to(&x, model)
            }
            _ if w == real => pad_to(x, model),
            _ => Err(PolicyError::Input(format!(
                "expected last dim to be {real} or {model}, got {w}"
            ))),
        }
    }

    /// `preprocess(proprio, action)`.
    pub fn preprocess(&self, proprio: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok(match self {
            Self::Ee6d => {
                (zero_channels(proprio, &EE6D_GRIPPERS)?, zero_channels(action, &EE6D_GRIPPERS)?)
            }
            Self::Joint => {
                (zero_channels(proprio, &JOINT_GRIPPERS)?, zero_channels(action, &JOINT_GRIPPERS)?)
            }
            Self::AgibotEe6d => (proprio.shallow_clone(), action.shallow_clone()),
            Self::FrankaJoint7 | Self::Auto { .. } => {
                (proprio.shallow_clone(), self.pad_model(action)?)
            }
            Self::So101Bimanual => (
                zero_channels(&self.pad_model(proprio)?, &SO101_GRIPPERS)?,
                zero_channels(&self.pad_model(action)?, &SO101_GRIPPERS)?,
            ),
        })
    }

    /// `compute_loss(pred, target)`: named terms in LeRobot's order (the total is their sum).
    pub fn compute_loss(&self, pred: &Tensor, target: &Tensor) -> Result<Vec<(String, Tensor)>> {
        let (pred, target) = match self {
            Self::FrankaJoint7 | Self::Auto { .. } | Self::So101Bimanual => {
                (self.pad_model(pred)?, self.pad_model(target)?)
            }
            _ => (pred.shallow_clone(), target.shallow_clone()),
        };
        if pred.size() != target.size() {
            return Err(PolicyError::Input(format!(
                "pred {:?} and target {:?} shapes differ",
                pred.size(),
                target.size()
            )));
        }
        let (p, t) = (&pred, &target);
        let w = p.size().last().copied().unwrap_or(0);
        let need = |n: i64| -> Result<()> {
            if w < n {
                Err(PolicyError::Input(format!("action width {w}, the space needs {n}")))
            } else {
                Ok(())
            }
        };
        let term = |n: &str, t: Tensor| (n.to_string(), t);
        Ok(match self {
            Self::Ee6d | Self::AgibotEe6d => {
                need(20)?;
                let pos =
                    mse_range(p, t, 0, 3)?.f_add(&mse_range(p, t, 10, 3)?)?.f_mul_scalar(500.0)?;
                let rot =
                    mse_range(p, t, 3, 6)?.f_add(&mse_range(p, t, 13, 6)?)?.f_mul_scalar(10.0)?;
                let grip = if *self == Self::Ee6d {
                    bce_mean(p, t, &EE6D_GRIPPERS)?
                } else {
                    mse(p, t, &EE6D_GRIPPERS)?.f_mul_scalar(10.0)?
                };
                vec![
                    term("position_loss", pos),
                    term("rotate6D_loss", rot),
                    term("gripper_loss", grip),
                ]
            }
            Self::Joint => {
                need(14)?;
                let grip = bce_mean(p, t, &JOINT_GRIPPERS)?.f_mul_scalar(0.1)?;
                let joints: Vec<i64> = (0..w).filter(|c| !JOINT_GRIPPERS.contains(c)).collect();
                vec![term("joints_loss", mse(p, t, &joints)?), term("gripper_loss", grip)]
            }
            Self::FrankaJoint7 | Self::Auto { .. } => {
                vec![term("joints_loss", mse_range(p, t, 0, self.real_dim())?)]
            }
            Self::So101Bimanual => vec![
                term("joints_loss", mse_range(p, t, 0, 12)?),
                term("gripper_loss", mse(p, t, &SO101_GRIPPERS)?),
                term("left_arm_loss", mse_range(p, t, 0, 6)?),
                term("right_arm_loss", mse_range(p, t, 6, 6)?),
            ],
        })
    }

    /// `postprocess(action)`: sigmoid on BCE grippers, trimmed to the real width.
    pub fn postprocess(&self, action: &Tensor) -> Result<Tensor> {
        let sigmoid = |a: &Tensor, ch: &[i64]| -> Result<Tensor> {
            let w = a.size().last().copied().unwrap_or(0);
            if ch.iter().any(|&c| c >= w) {
                return Ok(a.shallow_clone());
            }
            let mut m = vec![false; w as usize];
            for &c in ch {
                m[c as usize] = true;
            }
            let mask = Tensor::f_from_slice(&m)?.f_to_device(a.device())?;
            Ok(a.f_sigmoid()?.f_where_self(&mask, a)?)
        };
        Ok(match self {
            Self::Ee6d => sigmoid(action, &EE6D_GRIPPERS)?,
            Self::Joint => sigmoid(action, &JOINT_GRIPPERS)?,
            Self::AgibotEe6d => action.shallow_clone(),
            Self::FrankaJoint7 | Self::Auto { .. } => action.f_narrow(-1, 0, self.real_dim())?,
            Self::So101Bimanual => {
                let w = action.size().last().copied().unwrap_or(0);
                if w < 12 {
                    return Err(PolicyError::Input(format!(
                        "expected at least 12 dims in action, got {w}"
                    )));
                }
                sigmoid(action, &SO101_GRIPPERS)?.f_narrow(-1, 0, 12)?
            }
        })
    }

    /// Whether `postprocess` squashes gripper channels with a sigmoid (their targets must be in
    /// [0, 1]).
    pub fn bce_grippers(&self) -> &'static [i64] {
        match self {
            Self::Ee6d => &EE6D_GRIPPERS,
            Self::Joint => &JOINT_GRIPPERS,
            _ => &[],
        }
    }
}
