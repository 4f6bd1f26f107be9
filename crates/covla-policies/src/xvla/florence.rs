//! Florence-2 without its text decoder (`model.vlm`): the DaViT tower, the multi-modal
//! projector, and the BART encoder, combined as X-VLA's `forward_vlm`.

use super::bart::BartEncoder;
use super::config::FlorenceConfig;
use super::davit::VisionTower;
use crate::nn::{Device, Init, Kind, LayerNorm, Linear, ParamStore, Tensor};
use crate::{PolicyError, Result};

/// Key of the projector's fixed cosine table (a buffer: in the checkpoint, never trained).
pub const TEMPORAL_TABLE: &str =
    "model.vlm.multi_modal_projector.visual_temporal_embed.pos_idx_to_embed";

/// `Florence2VisionPositionalEmbeddingCosine1D`'s table, (rows, dim): sin at even columns,
/// cos at odd ones, frequencies exp(-ln(10000)·j/(dim/2)).
pub fn cosine_table(rows: i64, dim: i64, device: Device) -> Result<Tensor> {
    let half = dim / 2;
    let emb = (10_000f64).ln() / half.max(1) as f64;
    // float32 throughout, as transformers computes it.
    let freqs =
        Tensor::f_arange(half, (Kind::Float, tch::Device::Cpu))?.f_mul_scalar(-emb)?.f_exp()?;
    let args = Tensor::f_arange(rows, (Kind::Float, tch::Device::Cpu))?
        .f_unsqueeze(1)?
        .f_mul(&freqs.f_unsqueeze(0)?)?;
    let table = Tensor::f_zeros([rows, dim], (Kind::Float, tch::Device::Cpu))?;
    let even = Tensor::f_arange_start_step(0, dim, 2, (Kind::Int64, tch::Device::Cpu))?;
    let odd = Tensor::f_arange_start_step(1, dim, 2, (Kind::Int64, tch::Device::Cpu))?;
    let table = table.f_index_copy(1, &even, &args.f_sin()?.f_narrow(1, 0, even.size()[0])?)?;
    let table = table.f_index_copy(1, &odd, &args.f_cos()?.f_narrow(1, 0, odd.size()[0])?)?;
    Ok(table.f_to_device(device.tch())?)
}

/// `Florence2MultiModalProjector`: 2-D learned positions, the cosine temporal embedding,
/// [spatial mean; tokens], projection and LayerNorm.
#[derive(Debug)]
pub struct Projector {
    /// C_last -> projection_dim, no bias.
    pub image_projection: Linear,
    /// Norm of the projected tokens.
    pub image_proj_norm: LayerNorm,
    /// Row positions, (max_pos, C/2).
    pub row_embeddings: Tensor,
    /// Column positions, (max_pos, C − C/2).
    pub column_embeddings: Tensor,
    /// Temporal table, (max_temporal, C).
    pub temporal: Tensor,
}

impl Projector {
    /// features (N, C, h, w) -> tokens (N, 1 + h·w, projection_dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let [n, c, h, w] = x.size()[..] else {
            return Err(PolicyError::Input(format!("projector input {:?}", x.size())));
        };
        let max = self.row_embeddings.size()[0];
        if h > max || w > max {
            return Err(PolicyError::Input(format!(
                "a {h}x{w} feature map exceeds the {max} learned image positions \
                 (max_position_embeddings): the input image is too large for this model"
            )));
        }
        let dev = x.device();
        let cols = Tensor::f_embedding(
            &self.column_embeddings,
            &Tensor::f_arange(w, (Kind::Int64, dev))?,
            -1,
            false,
            false,
        )?;
        let rows = Tensor::f_embedding(
            &self.row_embeddings,
            &Tensor::f_arange(h, (Kind::Int64, dev))?,
            -1,
            false,
            false,
        )?;
        let pos = Tensor::f_cat(
            &[cols.f_unsqueeze(0)?.f_repeat([h, 1, 1])?, rows.f_unsqueeze(1)?.f_repeat([1, w, 1])?],
            -1,
        )?
        .f_permute([2, 0, 1])?
        .f_unsqueeze(0)?;
        let tokens = x.f_add(&pos)?.f_flatten(2, 3)?.f_transpose(1, 2)?;
        let temporal = self.temporal.f_narrow(0, 0, 1)?.f_unsqueeze(1)?;
        let tokens = tokens.f_add(&temporal.f_to_kind(tokens.kind())?)?;
        let spatial = tokens.f_mean_dim(1, true, None::<Kind>)?;
        let all = Tensor::f_cat(&[spatial, tokens], 1)?;
        debug_assert_eq!(all.size(), [n, 1 + h * w, c]);
        self.image_proj_norm.forward(&self.image_projection.forward(&all)?)
    }
}

/// `Florence2Model` with the decoder deleted.
#[derive(Debug)]
pub struct Florence {
    /// DaViT.
    pub vision_tower: VisionTower,
    /// Image-token projector.
    pub multi_modal_projector: Projector,
    /// BART encoder.
    pub language_model: BartEncoder,
}

/// What `forward_vlm` returns.
#[derive(Debug)]
pub struct VlmOutputs {
    /// Per-view image tokens, (B, V, T, D) (zeros for invalid views).
    pub image_features: Tensor,
    /// BART encoder output over [view-0 tokens; prompt embeddings], (B, T + L, D).
    pub vlm_features: Tensor,
    /// Views 1.. flattened, (B, (V − 1)·T, D).
    pub aux_visual_inputs: Tensor,
}

impl Florence {
    /// Registers every variable under `model.vlm`.
    pub fn new(store: &mut ParamStore, c: &FlorenceConfig) -> Result<Self> {
        let v = &c.vision;
        let vision_tower = VisionTower::new(store, "model.vlm.vision_tower", v)?;
        let last =
            *v.embed_dim.last().ok_or_else(|| PolicyError::Config("no DaViT stage".into()))?;
        let p = "model.vlm.multi_modal_projector";
        let image_projection = Linear::with_init(
            store,
            &format!("{p}.image_projection"),
            last,
            v.projection_dim,
            false,
            Init::Normal(0.02),
            Init::Zeros,
        )?;
        let image_proj_norm =
            LayerNorm::new(store, &format!("{p}.image_proj_norm"), v.projection_dim, 1e-5)?;
        let e = format!("{p}.image_position_embed");
        let row_embeddings = store.var(
            &format!("{e}.row_embeddings.weight"),
            &[v.max_position_embeddings, last / 2],
            Init::Normal(0.02),
        )?;
        let column_embeddings = store.var(
            &format!("{e}.column_embeddings.weight"),
            &[v.max_position_embeddings, last - last / 2],
            Init::Normal(0.02),
        )?;
        let temporal = store.var_with(
            TEMPORAL_TABLE,
            &[v.max_temporal_embeddings, last],
            Init::Zeros,
            Kind::Float,
            covla_params::Role::Frozen,
        )?;
        let table = cosine_table(v.max_temporal_embeddings, last, store.device())?;
        tch::no_grad(|| temporal.shallow_clone().f_copy_(&table))?;
        let language_model = BartEncoder::new(store, "model.vlm.language_model", &c.text)?;
        Ok(Self {
            vision_tower,
            multi_modal_projector: Projector {
                image_projection,
                image_proj_norm,
                row_embeddings,
                column_embeddings,
                temporal,
            },
            language_model,
        })
    }

    /// `get_image_features(...).pooler_output`: (N, 3, H, W) -> (N, T, D).
    pub fn image_features(&self, pixels: &Tensor, train: bool) -> Result<Tensor> {
        self.multi_modal_projector.forward(&self.vision_tower.forward(pixels, train)?)
    }

    /// `XVLAModel.forward_vlm`: images (B, V, 3, H, W), mask (B, V) bool, ids (B, L).
    pub fn forward_vlm(
        &self,
        input_ids: &Tensor,
        pixels: &Tensor,
        mask: &Tensor,
        train: bool,
    ) -> Result<VlmOutputs> {
        let s = pixels.size();
        let [b, v, ch, h, w] = s[..] else {
            return Err(PolicyError::Input(format!("images (B, V, 3, H, W) expected, got {s:?}")));
        };
        let flat_mask = mask.f_reshape([-1])?.f_to_kind(Kind::Bool)?;
        let flat = pixels.f_reshape([b * v, ch, h, w])?;
        let valid_idx = flat_mask.f_nonzero()?.f_squeeze_dim(1)?;
        if valid_idx.size()[0] == 0 {
            return Err(PolicyError::Input(
                "at least one image view must be valid per batch".into(),
            ));
        }
        let feats = self.image_features(&flat.f_index_select(0, &valid_idx)?, train)?;
        let [_, t, d] = feats.size()[..] else {
            return Err(PolicyError::Input("image features are not (N, T, D)".into()));
        };
        let all = Tensor::f_zeros([b * v, t, d], (feats.kind(), feats.device()))?
            .f_index_copy(0, &valid_idx, &feats)?;
        let image_features = all.f_view([b, v, t, d])?;
        let text = self.language_model.embed(input_ids)?;
        let merged =
            Tensor::f_cat(&[image_features.f_select(1, 0)?, text.f_to_kind(feats.kind())?], 1)?;
        let vlm_features = self.language_model.forward(&merged, train)?;
        let aux_visual_inputs = image_features.f_narrow(1, 1, v - 1)?.f_reshape([b, -1, d])?;
        Ok(VlmOutputs { image_features, vlm_features, aux_visual_inputs })
    }

    /// Every Linear of the VLM (LoRA targets).
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = self.vision_tower.linears_mut();
        out.push(&mut self.multi_modal_projector.image_projection);
        out.extend(self.language_model.linears_mut());
        out
    }
}
