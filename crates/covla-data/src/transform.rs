//! Image transforms of the policies: SmolVLA's resize-with-pad to 512 and [-1, 1], X-VLA's
//! ImageNet normalisation. Images are CHW float32.

/// ImageNet mean (R, G, B).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet std (R, G, B).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// `F.interpolate(mode="bilinear", align_corners=False, antialias=False)` of a CHW image.
pub fn resize_bilinear(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    if (oh, ow) == (h, w) {
        return src.to_vec();
    }
    // torch: src = (dst + 0.5) * in/out - 0.5, clamped at 0; the upper neighbour clamps to the edge.
    let axis = |out: usize, inp: usize| -> Vec<(usize, usize, f32)> {
        let scale = inp as f32 / out as f32;
        (0..out)
            .map(|d| {
                let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s as usize).min(inp - 1);
                let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let ys = axis(oh, h);
    let xs = axis(ow, w);
    let mut out = vec![0f32; c * oh * ow];
    for ch in 0..c {
        let plane = &src[ch * h * w..(ch + 1) * h * w];
        for (oy, &(y0, y1, ly)) in ys.iter().enumerate() {
            for (ox, &(x0, x1, lx)) in xs.iter().enumerate() {
                let top = plane[y0 * w + x0] * (1.0 - lx) + plane[y0 * w + x1] * lx;
                let bot = plane[y1 * w + x0] * (1.0 - lx) + plane[y1 * w + x1] * lx;
                out[ch * oh * ow + oy * ow + ox] = top * (1.0 - ly) + bot * ly;
            }
        }
    }
    out
}

/// SmolVLA's `resize_with_pad`: keep the aspect ratio, bilinear resize, pad with `pad_value` on
/// the left and top. Returns the (target_h, target_w) image.
pub fn resize_with_pad(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    target_h: usize,
    target_w: usize,
    pad_value: f32,
) -> Vec<f32> {
    let ratio = (w as f64 / target_w as f64).max(h as f64 / target_h as f64);
    let rh = ((h as f64 / ratio) as usize).clamp(1, target_h);
    let rw = ((w as f64 / ratio) as usize).clamp(1, target_w);
    let resized = resize_bilinear(src, c, h, w, rh, rw);
    let (ph, pw) = (target_h - rh, target_w - rw);
    let mut out = vec![pad_value; c * target_h * target_w];
    for ch in 0..c {
        for y in 0..rh {
            let dst = ch * target_h * target_w + (y + ph) * target_w + pw;
            out[dst..dst + rw]
                .copy_from_slice(&resized[ch * rh * rw + y * rw..ch * rh * rw + (y + 1) * rw]);
        }
    }
    out
}

/// SmolVLA image preprocessing: resize-with-pad (pad 0) to `size` x `size`, then `x * 2 - 1`.
pub fn smolvla_image(src: &[f32], c: usize, h: usize, w: usize, size: usize) -> Vec<f32> {
    let mut out = resize_with_pad(src, c, h, w, size, size, 0.0);
    for v in &mut out {
        *v = *v * 2.0 - 1.0;
    }
    out
}

/// X-VLA image preprocessing: `(x - mean) / std` per channel with ImageNet statistics.
pub fn imagenet_normalize(img: &mut [f32], c: usize) {
    let n = img.len() / c.max(1);
    for ch in 0..c.min(3) {
        for v in &mut img[ch * n..(ch + 1) * n] {
            *v = (*v - IMAGENET_MEAN[ch]) / IMAGENET_STD[ch];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_matches_torch_half_pixel_rule() {
        // torch.nn.functional.interpolate([[0, 1, 2, 3]], size=2, bilinear, align_corners=False) = [0.5, 2.5]
        let out = resize_bilinear(&[0.0, 1.0, 2.0, 3.0], 1, 1, 4, 1, 2);
        assert_eq!(out, vec![0.5, 2.5]);
        // Upsampling [0, 1] to 4: [0, 0.25, 0.75, 1].
        let up = resize_bilinear(&[0.0, 1.0], 1, 1, 2, 1, 4);
        assert_eq!(up, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn pad_goes_left_and_top() {
        // A 2x4 image into 4x4: ratio 1, resized 2x4, two rows of padding on top.
        let img: Vec<f32> = (0..8).map(|v| v as f32).collect();
        let out = resize_with_pad(&img, 1, 2, 4, 4, 4, -1.0);
        assert!(out[..8].iter().all(|&v| v == -1.0));
        assert_eq!(&out[8..], img.as_slice());
        // A 4x2 image into 4x4: two columns of padding on the left.
        let out = resize_with_pad(&img, 1, 4, 2, 4, 4, -1.0);
        assert_eq!(&out[0..4], &[-1.0, -1.0, 0.0, 1.0]);
        let s = smolvla_image(&[1.0; 3 * 48 * 64], 3, 48, 64, 512);
        assert_eq!(s.len(), 3 * 512 * 512);
        assert_eq!(s[0], -1.0); // padding (0) maps to -1
        assert_eq!(s[511 * 512 + 511], 1.0);
    }

    #[test]
    fn imagenet() {
        let mut v = vec![0.485, 0.456 + 0.224, 0.406 - 0.225];
        imagenet_normalize(&mut v, 3);
        assert!(v[0].abs() < 1e-6 && (v[1] - 1.0).abs() < 1e-6 && (v[2] + 1.0).abs() < 1e-6);
    }
}
