//! Anti-aliased software rasteriser for the top and wrist cameras.
//!
//! Every primitive is a signed distance function (SDF) in table units; a pixel's coverage is
//! `clamp(0.5 - d * pixels_per_unit, 0, 1)` evaluated at the pixel centre, which is the
//! analytic box-filter approximation of edge coverage. This is as smooth as 4x4 supersampling
//! for these shapes at a sixteenth of the cost, and only pixels inside each primitive's
//! bounding box are visited.
//!
//! # Image layout
//! [`Image`] is 8-bit sRGB, row-major HWC: byte `(row * width + col) * 3 + channel`, channel
//! 0 = red. Row 0 is the top of the picture. In the top camera row 0 is the far edge of the
//! table (`y = +1`) and column 0 the left edge (`x = -1`); the wrist camera uses the same
//! orientation, centred on the gripper.

use crate::TabletopError;
use crate::scene::{OBJECT_RADIUS, ReceptacleKind, Scene, Shape};

/// Smallest supported camera side length in pixels.
pub const MIN_RESOLUTION: usize = 32;
/// Largest supported camera side length in pixels.
pub const MAX_RESOLUTION: usize = 256;
/// Default camera side length in pixels.
pub const DEFAULT_RESOLUTION: usize = 64;
/// Default half-extent of the wrist camera's square field of view, in table units.
pub const DEFAULT_WRIST_HALF_EXTENT: f32 = 0.3;

/// Colour of the table surface.
pub const TABLE_RGB: [u8; 3] = [205, 185, 150];
/// Colour beyond the table's edge (visible in the wrist camera only).
pub const FLOOR_RGB: [u8; 3] = [70, 85, 110];
/// Colour of the gripper's fingers.
pub const FINGER_RGB: [u8; 3] = [45, 45, 50];
/// Colour of a plate's face.
pub const PLATE_RGB: [u8; 3] = [245, 245, 245];
/// Colour of a bowl's rim.
pub const BOWL_RIM_RGB: [u8; 3] = [60, 60, 75];
/// Colour of a bowl's inside.
pub const BOWL_INSIDE_RGB: [u8; 3] = [115, 115, 135];
const PLATE_RIM_RGB: [u8; 3] = [170, 170, 178];
const PALM_RGB: [u8; 3] = [85, 85, 95];
const ARM_RGB: [u8; 3] = [130, 130, 140];
const SHADOW_RGB: [u8; 3] = [0, 0, 0];

/// Finger centres are this far from the gripper centre when open.
pub const FINGER_OFFSET_OPEN: f32 = 0.16;
/// Finger centres are this far from the gripper centre when closed.
pub const FINGER_OFFSET_CLOSED: f32 = 0.13;
const FINGER_HALF: [f32; 2] = [0.025, 0.06];
/// A held (lifted) object is drawn this much larger, as it is closer to the camera.
const LIFT_SCALE: f32 = 1.15;

/// An 8-bit RGB image, row-major HWC (see the module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl Image {
    /// A black image.
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0; width * height * 3] }
    }

    /// Wraps raw HWC bytes; `data.len()` must be `width * height * 3`.
    pub fn from_raw(width: usize, height: usize, data: Vec<u8>) -> Result<Self, TabletopError> {
        if data.len() != width * height * 3 {
            return Err(TabletopError::Encode(format!(
                "{} bytes for a {width}x{height} RGB image",
                data.len()
            )));
        }
        Ok(Self { width, height, data })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Raw HWC bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Consumes the image, returning its HWC bytes.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// The pixel at column `x`, row `y`, or `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y * self.width + x) * 3;
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }

    /// The image turned `quarter_turns` x 90 degrees counter-clockwise (a square image keeps
    /// its size; a non-square one swaps width and height on odd turns).
    pub fn rotated(self, quarter_turns: u8) -> Image {
        let (w, h) = (self.width, self.height);
        let turns = quarter_turns % 4;
        if turns == 0 {
            return self;
        }
        let (ow, oh) = if turns % 2 == 1 { (h, w) } else { (w, h) };
        let mut data = vec![0; self.data.len()];
        for r in 0..oh {
            for c in 0..ow {
                // Source pixel of output (r, c) under each turn.
                let (sr, sc) = match turns {
                    1 => (c, w - 1 - r),
                    2 => (h - 1 - r, w - 1 - c),
                    _ => (h - 1 - c, r),
                };
                let (o, i) = ((r * ow + c) * 3, (sr * w + sc) * 3);
                data[o..o + 3].copy_from_slice(&self.data[i..i + 3]);
            }
        }
        Image { width: ow, height: oh, data }
    }

    /// Places `self` and `right` side by side (heights must match), e.g. top | wrist.
    pub fn hstack(&self, right: &Image) -> Result<Image, TabletopError> {
        if self.height != right.height {
            return Err(TabletopError::Encode(format!(
                "cannot stack heights {} and {}",
                self.height, right.height
            )));
        }
        let width = self.width + right.width;
        let mut data = Vec::with_capacity(width * self.height * 3);
        for row in 0..self.height {
            data.extend_from_slice(&self.data[row * self.width * 3..(row + 1) * self.width * 3]);
            data.extend_from_slice(&right.data[row * right.width * 3..(row + 1) * right.width * 3]);
        }
        Ok(Image { width, height: self.height, data })
    }
}

/// A square orthographic camera looking straight down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Table point at the image centre.
    pub centre: [f32; 2],
    /// Half the side of the visible square, in table units.
    pub half_extent: f32,
}

impl Camera {
    /// The top camera: the whole table `[-1, 1]^2`.
    pub fn top() -> Self {
        Self { centre: [0.0, 0.0], half_extent: 1.0 }
    }

    /// The wrist camera: a square of half side `half_extent` centred on the gripper.
    pub fn wrist(scene: &Scene, half_extent: f32) -> Self {
        Self { centre: scene.gripper.pos, half_extent }
    }

    /// Continuous pixel coordinates `(column, row)` of table point `p` in a `res x res` image;
    /// pixel `(c, r)` covers `[c, c+1) x [r, r+1)`.
    pub fn project(&self, p: [f32; 2], res: usize) -> [f32; 2] {
        let s = res as f32 / (2.0 * self.half_extent);
        [
            (p[0] - self.centre[0] + self.half_extent) * s,
            (self.centre[1] + self.half_extent - p[1]) * s,
        ]
    }
}

/// Renders scenes; holds a reusable accumulation buffer so rendering does not allocate it anew.
#[derive(Debug, Clone)]
pub struct Renderer {
    resolution: usize,
    wrist_half_extent: f32,
    accum: Vec<[f32; 3]>,
}

/// Per-camera mapping between table units and pixels.
#[derive(Clone, Copy)]
struct View {
    res: usize,
    x0: f32,
    y_top: f32,
    /// Pixels per table unit.
    scale: f32,
}

fn rgbf(c: [u8; 3]) -> [f32; 3] {
    [f32::from(c[0]), f32::from(c[1]), f32::from(c[2])]
}

fn darken(c: [u8; 3], k: f32) -> [f32; 3] {
    let c = rgbf(c);
    [c[0] * k, c[1] * k, c[2] * k]
}

fn sd_circle(p: [f32; 2], r: f32) -> f32 {
    p[0].hypot(p[1]) - r
}

fn sd_box(p: [f32; 2], b: [f32; 2]) -> f32 {
    let qx = p[0].abs() - b[0];
    let qy = p[1].abs() - b[1];
    qx.max(0.0).hypot(qy.max(0.0)) + qx.max(qy).min(0.0)
}

/// Equilateral triangle with half side `r`, centroid at the origin, apex towards +y
/// (Inigo Quilez's exact SDF).
fn sd_triangle(p: [f32; 2], r: f32) -> f32 {
    const K: f32 = 1.732_050_8; // sqrt(3)
    let mut x = p[0].abs() - r;
    let mut y = p[1] + r / K;
    if x + K * y > 0.0 {
        (x, y) = ((x - K * y) / 2.0, (-K * x - y) / 2.0);
    }
    x -= x.clamp(-2.0 * r, 0.0);
    -x.hypot(y) * y.signum()
}

fn sd_cross(p: [f32; 2], r: f32) -> f32 {
    let w = r * 0.4;
    sd_box(p, [r, w]).min(sd_box(p, [w, r]))
}

/// SDF of an object shape scaled by `k`, and its bounding radius.
fn shape_sdf(shape: Shape, k: f32) -> (impl Fn([f32; 2]) -> f32, f32) {
    let r = OBJECT_RADIUS * k;
    let f = move |p: [f32; 2]| match shape {
        Shape::Cube => sd_box(p, [r * 0.9, r * 0.9]),
        Shape::Disc => sd_circle(p, r),
        Shape::Triangle => sd_triangle(p, r * 1.2),
        Shape::Cross => sd_cross(p, r * 1.1),
    };
    (f, r * 1.45)
}

impl Renderer {
    /// A renderer for `resolution x resolution` cameras and the given wrist field of view.
    pub fn new(resolution: usize, wrist_half_extent: f32) -> Result<Self, TabletopError> {
        if !(MIN_RESOLUTION..=MAX_RESOLUTION).contains(&resolution) {
            return Err(TabletopError::Resolution {
                got: resolution,
                min: MIN_RESOLUTION,
                max: MAX_RESOLUTION,
            });
        }
        if !(wrist_half_extent.is_finite() && wrist_half_extent > 0.0 && wrist_half_extent <= 1.0) {
            return Err(TabletopError::WristExtent(wrist_half_extent));
        }
        Ok(Self { resolution, wrist_half_extent, accum: vec![[0.0; 3]; resolution * resolution] })
    }

    /// Camera side length in pixels.
    pub fn resolution(&self) -> usize {
        self.resolution
    }

    /// The wrist camera for `scene`.
    pub fn wrist_camera(&self, scene: &Scene) -> Camera {
        Camera::wrist(scene, self.wrist_half_extent)
    }

    /// Renders `scene` through `camera`.
    pub fn render(&mut self, scene: &Scene, camera: &Camera) -> Image {
        let res = self.resolution;
        let view = View {
            res,
            x0: camera.centre[0] - camera.half_extent,
            y_top: camera.centre[1] + camera.half_extent,
            scale: res as f32 / (2.0 * camera.half_extent),
        };
        let (c, h) = (camera.centre, camera.half_extent);
        let inside_table =
            c[0] - h >= -1.0 && c[0] + h <= 1.0 && c[1] - h >= -1.0 && c[1] + h <= 1.0;
        if inside_table {
            // The common case (always for the top camera): no table edge to anti-alias.
            self.accum.fill(rgbf(TABLE_RGB));
        } else {
            self.accum.fill(rgbf(FLOOR_RGB));
            let table = rgbf(TABLE_RGB);
            self.fill(view, [0.0, 0.0], 1.01, |p| sd_box(p, [1.0, 1.0]), table, None, 1.0);
        }
        self.draw_scene(scene, view);
        let mut data = Vec::with_capacity(res * res * 3);
        for px in &self.accum {
            data.extend(px.map(|v| (v + 0.5).clamp(0.0, 255.0) as u8));
        }
        Image { width: res, height: res, data }
    }

    fn draw_scene(&mut self, scene: &Scene, v: View) {
        for r in &scene.receptacles {
            let c = r.pos;
            match r.kind {
                ReceptacleKind::Plate => {
                    let rr = ReceptacleKind::PLATE_RADIUS;
                    let rim = Some((0.025, rgbf(PLATE_RIM_RGB)));
                    self.fill(v, c, rr, |p| sd_circle(p, rr), rgbf(PLATE_RGB), rim, 1.0);
                }
                ReceptacleKind::Bowl => {
                    let (ro, ri) = (ReceptacleKind::BOWL_OUTER, ReceptacleKind::BOWL_INNER);
                    self.fill(v, c, ro, |p| sd_circle(p, ro), rgbf(BOWL_RIM_RGB), None, 1.0);
                    self.fill(v, c, ri, |p| sd_circle(p, ri), rgbf(BOWL_INSIDE_RGB), None, 1.0);
                }
                ReceptacleKind::Zone(colour) => {
                    let h = ReceptacleKind::ZONE_HALF;
                    let col = rgbf(colour.rgb());
                    self.fill(v, c, h * 1.5, |p| sd_box(p, [h, h]), col, None, 0.45);
                    let border = |p: [f32; 2]| sd_box(p, [h - 0.015, h - 0.015]).abs() - 0.015;
                    self.fill(v, c, h * 1.5, border, col, None, 1.0);
                }
            }
        }
        let held = scene.gripper.held;
        for (i, o) in scene.objects.iter().enumerate() {
            if held != Some(i) {
                self.draw_object(v, o.kind.shape, o.kind.colour.rgb(), o.pos, 1.0);
            }
        }
        if let Some(o) = held.and_then(|i| scene.objects.get(i)) {
            // A soft offset shadow and a larger silhouette read as "lifted".
            let (sdf, bound) = shape_sdf(o.kind.shape, LIFT_SCALE);
            let sp = [o.pos[0] + 0.035, o.pos[1] - 0.035];
            self.fill(v, sp, bound, &sdf, rgbf(SHADOW_RGB), None, 0.3);
            self.draw_object(v, o.kind.shape, o.kind.colour.rgb(), o.pos, LIFT_SCALE);
        }
        self.draw_gripper(scene, v);
    }

    fn draw_object(&mut self, v: View, shape: Shape, rgb: [u8; 3], pos: [f32; 2], k: f32) {
        let (sdf, bound) = shape_sdf(shape, k);
        self.fill(v, pos, bound, sdf, rgbf(rgb), Some((0.016, darken(rgb, 0.55))), 1.0);
    }

    fn draw_gripper(&mut self, scene: &Scene, v: View) {
        let g = scene.gripper;
        let [gx, gy] = g.pos;
        let s = if g.closed { FINGER_OFFSET_CLOSED } else { FINGER_OFFSET_OPEN };
        // The arm reaches in from the robot at the -y edge, then the palm, then the fingers.
        let arm = [gx, gy - 0.085 - 0.6];
        self.fill(v, arm, 0.62, |p| sd_box(p, [0.03, 0.6]), rgbf(ARM_RGB), None, 1.0);
        let palm_half = [s + FINGER_HALF[0], 0.022];
        let palm = [gx, gy - FINGER_HALF[1] - 0.02];
        self.fill(v, palm, s + 0.06, |p| sd_box(p, palm_half), rgbf(PALM_RGB), None, 1.0);
        for side in [-1.0, 1.0] {
            let c = [gx + side * s, gy];
            self.fill(v, c, 0.07, |p| sd_box(p, FINGER_HALF), rgbf(FINGER_RGB), None, 1.0);
        }
    }

    /// Blends an SDF primitive centred at `c` (bounded by the square of half side `bound`)
    /// with colour `col`, optional outline `(width, colour)`, and opacity `alpha`.
    #[allow(clippy::too_many_arguments)] // a private raster kernel; a struct would only add noise
    fn fill(
        &mut self,
        v: View,
        c: [f32; 2],
        bound: f32,
        sdf: impl Fn([f32; 2]) -> f32,
        col: [f32; 3],
        outline: Option<(f32, [f32; 3])>,
        alpha: f32,
    ) {
        let inv = 1.0 / v.scale;
        let pad = 1.0;
        let res = v.res as f32;
        let c0 = (((c[0] - bound - v.x0) * v.scale - pad).floor().max(0.0)) as usize;
        let c1 = (((c[0] + bound - v.x0) * v.scale + pad).ceil().clamp(0.0, res)) as usize;
        let r0 = (((v.y_top - (c[1] + bound)) * v.scale - pad).floor().max(0.0)) as usize;
        let r1 = (((v.y_top - (c[1] - bound)) * v.scale + pad).ceil().clamp(0.0, res)) as usize;
        for row in r0..r1 {
            let y = v.y_top - (row as f32 + 0.5) * inv - c[1];
            let line = &mut self.accum[row * v.res..(row + 1) * v.res];
            for (col_i, px) in line.iter_mut().enumerate().take(c1).skip(c0) {
                let x = v.x0 + (col_i as f32 + 0.5) * inv - c[0];
                let d = sdf([x, y]) * v.scale;
                let a = (0.5 - d).clamp(0.0, 1.0) * alpha;
                if a <= 0.0 {
                    continue;
                }
                let fill = match outline {
                    Some((w, oc)) => {
                        let t = (0.5 - (d + w * v.scale)).clamp(0.0, 1.0);
                        [
                            oc[0] + (col[0] - oc[0]) * t,
                            oc[1] + (col[1] - oc[1]) * t,
                            oc[2] + (col[2] - oc[2]) * t,
                        ]
                    }
                    None => col,
                };
                for ch in 0..3 {
                    px[ch] += (fill[ch] - px[ch]) * a;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sdfs_have_the_right_sign() {
        assert!(sd_box([0.0, 0.0], [0.1, 0.1]) < 0.0);
        assert!((sd_box([0.2, 0.0], [0.1, 0.1]) - 0.1).abs() < 1e-6);
        assert!(sd_triangle([0.0, 0.0], 0.1) < 0.0);
        assert!(sd_triangle([0.0, 0.2], 0.1) > 0.0, "apex is at 2r/sqrt3 = 0.115");
        assert!(sd_triangle([0.0, 0.1], 0.1) < 0.0);
        assert!(sd_triangle([0.09, 0.05], 0.1) > 0.0, "corners are cut");
        assert!(sd_cross([0.08, 0.0], 0.1) < 0.0);
        assert!(sd_cross([0.08, 0.08], 0.1) > 0.0);
    }

    #[test]
    fn bad_configs_are_errors() {
        assert!(matches!(Renderer::new(16, 0.3), Err(TabletopError::Resolution { got: 16, .. })));
        assert!(Renderer::new(257, 0.3).is_err());
        assert!(Renderer::new(64, 0.0).is_err());
        assert!(Renderer::new(64, f32::NAN).is_err());
        assert!(Renderer::new(32, 0.3).is_ok());
        assert!(Renderer::new(256, 1.0).is_ok());
    }

    #[test]
    fn projection_maps_table_corners() {
        let cam = Camera::top();
        assert_eq!(cam.project([-1.0, 1.0], 64), [0.0, 0.0]);
        assert_eq!(cam.project([1.0, -1.0], 64), [64.0, 64.0]);
        assert_eq!(cam.project([0.0, 0.0], 64), [32.0, 32.0]);
    }

    #[test]
    fn hstack_checks_heights() {
        let a = Image::new(2, 3);
        assert!(a.hstack(&Image::new(4, 2)).is_err());
        let s = a.hstack(&Image::new(4, 3)).unwrap();
        assert_eq!((s.width(), s.height(), s.data().len()), (6, 3, 54));
        assert!(Image::from_raw(2, 2, vec![0; 11]).is_err());
    }
}
