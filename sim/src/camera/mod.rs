//! The virtual hand camera: renders printed marks (the generator's own raster) on planes
//! and cylinders into a pinhole camera with OpenCV lens distortion, at a given pose and
//! zoom, with optical blur, sensor noise, uneven light, colour shift and occluders, and
//! returns the exact ground truth. Seeded: the same scene renders the same image.

pub mod cli;

use image::{Rgb, RgbImage};
use nalgebra::{Point2, Vector3};
use perception::camera::Camera;
use perception::geometry::Pose;
use perception::mark::{self, MarkDesign};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use std::sync::Arc;

/// A printed mark as the camera sees it: the generator's PNG raster and its physical size.
#[derive(Debug, Clone)]
pub struct MarkTexture {
    pub image: RgbImage,
    /// Side of the whole print (band + margin), metres.
    pub printed_side_m: f64,
    /// Side of the mark (outer edge of the band), metres.
    pub size_m: f64,
    /// QR modules per side.
    pub modules: usize,
}

impl MarkTexture {
    /// Raster a design at `dpi` (300 is plenty for the distances the cell uses).
    pub fn from_design(design: &MarkDesign, dpi: f64) -> Self {
        let (image, printed_side_m) = design.render_png(dpi);
        MarkTexture {
            image,
            printed_side_m,
            size_m: design.size_m,
            modules: design.modules,
        }
    }

    #[inline]
    fn sample(&self, u_m: f64, v_m: f64) -> Option<[f32; 3]> {
        let n = self.image.width() as f64;
        let fx = (u_m / self.printed_side_m + 0.5) * n - 0.5;
        let fy = (0.5 - v_m / self.printed_side_m) * n - 0.5;
        if fx < -0.5 || fy < -0.5 || fx > n - 0.5 || fy > n - 0.5 {
            return None;
        }
        let x0 = fx.floor().clamp(0.0, n - 1.0);
        let y0 = fy.floor().clamp(0.0, n - 1.0);
        let ax = (fx - x0).clamp(0.0, 1.0) as f32;
        let ay = (fy - y0).clamp(0.0, 1.0) as f32;
        let (x0, y0) = (x0 as u32, y0 as u32);
        let x1 = (x0 + 1).min(self.image.width() - 1);
        let y1 = (y0 + 1).min(self.image.height() - 1);
        let p = |x, y| self.image.get_pixel(x, y).0;
        let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
        let mut out = [0f32; 3];
        for k in 0..3 {
            let top = a[k] as f32 * (1.0 - ax) + b[k] as f32 * ax;
            let bot = c[k] as f32 * (1.0 - ax) + d[k] as f32 * ax;
            out[k] = top * (1.0 - ay) + bot * ay;
        }
        Some(out)
    }
}

/// The surface a mark is printed on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Plane,
    /// Axis parallel to the mark's y axis, printed face outwards.
    Cylinder {
        radius_m: f64,
    },
}

/// A mark placed in front of the camera, with the object body around it.
#[derive(Debug, Clone)]
pub struct SceneMark {
    pub texture: Arc<MarkTexture>,
    pub camera_from_mark: Pose,
    pub shape: Shape,
    /// Colour of the object surface around the print.
    pub body_colour: [u8; 3],
    /// How far the body extends beyond the mark centre (plane: half side; cylinder: half height), metres.
    pub body_half_m: f64,
}

/// Something in front of everything (another object), as a convex polygon in pixels.
#[derive(Debug, Clone)]
pub struct Occluder {
    pub polygon_px: Vec<[f64; 2]>,
    pub colour: [u8; 3],
}

/// Image degradations.
#[derive(Debug, Clone, Copy)]
pub struct Effects {
    /// Gaussian optical blur, pixels.
    pub blur_sigma_px: f64,
    /// Sensor noise standard deviation, grey levels (0..255).
    pub noise_sigma: f64,
    /// Overall light level (1 = nominal).
    pub light_gain: f64,
    /// Linear light gradient across the image in x and y (fraction, −1..1).
    pub light_gradient: [f64; 2],
    /// Per-channel colour gain (white balance error).
    pub colour_gain: [f64; 3],
}

impl Default for Effects {
    fn default() -> Self {
        Effects {
            blur_sigma_px: 0.5,
            noise_sigma: 2.0,
            light_gain: 1.0,
            light_gradient: [0.0, 0.0],
            colour_gain: [1.0, 1.0, 1.0],
        }
    }
}

/// What to render.
#[derive(Debug, Clone, Default)]
pub struct Scene {
    pub marks: Vec<SceneMark>,
    pub occluders: Vec<Occluder>,
    pub effects: Effects,
    /// Seed for the cluttered background and the sensor noise.
    pub seed: u64,
}

/// Exact ground truth for one scene mark.
#[derive(Debug, Clone)]
pub struct MarkTruth {
    pub camera_from_mark: Pose,
    /// Fraction of the band visible (in the image, facing the camera, not occluded).
    pub visible_fraction: f64,
    /// Smaller side of the projected QR code divided by its modules (px per module; the
    /// strict measure: the foreshortened direction).
    pub px_per_module: f64,
    /// Square root of the projected QR code's area divided by its modules (the mean measure).
    pub px_per_module_area: f64,
    /// Angle between the mark normal and the direction to the camera, rad.
    pub view_angle_rad: f64,
}

/// A rendered frame with its ground truth.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: RgbImage,
    pub truth: Vec<MarkTruth>,
}

/// The virtual camera.
#[derive(Debug, Clone)]
pub struct VirtualCamera {
    pub camera: Camera,
    /// Rays (z = 1) at the 2x2 sub-sample positions, row-major, (2W) x (2H).
    rays: Vec<[f64; 2]>,
}

const SS_OFF: [f64; 2] = [-0.25, 0.25];

/// Threads a frame is rendered on.
const RENDER_THREADS: usize = 2;

impl VirtualCamera {
    pub fn new(camera: Camera) -> Self {
        let (w, h) = (camera.width_px as usize, camera.height_px as usize);
        let mut rays = Vec::with_capacity(4 * w * h);
        for y in 0..2 * h {
            for x in 0..2 * w {
                let u = (x / 2) as f64 + SS_OFF[x % 2];
                let v = (y / 2) as f64 + SS_OFF[y % 2];
                let (a, b) = camera.undistort_px(u, v);
                rays.push([a, b]);
            }
        }
        VirtualCamera { camera, rays }
    }

    /// The same camera zoomed by `factor` (focal length scaled).
    pub fn zoomed(&self, factor: f64) -> Self {
        let mut c = self.camera;
        c.fx_px *= factor;
        c.fy_px *= factor;
        VirtualCamera::new(c)
    }

    fn hit(m: &SceneMark, mark_from_camera: &Pose, dir: &Vector3<f64>) -> Option<(f64, [f32; 3])> {
        let o = mark_from_camera.translation.vector;
        let d = mark_from_camera.rotation * dir;
        let tex = &m.texture;
        match m.shape {
            Shape::Plane => {
                if d.z.abs() < 1e-12 {
                    return None;
                }
                let t = -o.z / d.z;
                if t <= 0.0 {
                    return None;
                }
                let p = o + d * t;
                if let Some(c) = tex.sample(p.x, p.y) {
                    return Some((t, c));
                }
                if p.x.abs() < m.body_half_m && p.y.abs() < m.body_half_m {
                    let b = m.body_colour;
                    return Some((t, [b[0] as f32, b[1] as f32, b[2] as f32]));
                }
                None
            }
            Shape::Cylinder { radius_m: r } => {
                // Axis along y through (0, 0, -r).
                let (ox, oz) = (o.x, o.z + r);
                let a = d.x * d.x + d.z * d.z;
                if a < 1e-15 {
                    return None;
                }
                let b = 2.0 * (ox * d.x + oz * d.z);
                let c = ox * ox + oz * oz - r * r;
                let disc = b * b - 4.0 * a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / (2.0 * a);
                if t <= 0.0 {
                    return None;
                }
                let p = o + d * t;
                if p.y.abs() > m.body_half_m {
                    return None;
                }
                let phi = p.x.atan2(p.z + r);
                let u = r * phi;
                if let Some(c) = tex.sample(u, p.y) {
                    return Some((t, c));
                }
                let b = m.body_colour;
                Some((t, [b[0] as f32, b[1] as f32, b[2] as f32]))
            }
        }
    }

    fn surface_point_m(m: &SceneMark, u_m: f64, v_m: f64) -> (Vector3<f64>, Vector3<f64>) {
        match m.shape {
            Shape::Plane => (Vector3::new(u_m, v_m, 0.0), Vector3::z()),
            Shape::Cylinder { radius_m: r } => {
                let a = u_m / r;
                (
                    Vector3::new(r * a.sin(), v_m, -r * (1.0 - a.cos())),
                    Vector3::new(a.sin(), 0.0, a.cos()),
                )
            }
        }
    }

    fn truth(&self, m: &SceneMark, occluders: &[Occluder]) -> MarkTruth {
        let s = m.texture.size_m;
        let (mut seen, mut total) = (0usize, 0usize);
        let n = 24;
        for i in 0..=n {
            for j in 0..=n {
                let u = (i as f64 / n as f64 - 0.5) * s;
                let v = (j as f64 / n as f64 - 0.5) * s;
                let a = (u.abs()).max(v.abs()) / s;
                if a < mark::INNER - 0.02 {
                    continue; // band only
                }
                total += 1;
                let (p, nrm) = Self::surface_point_m(m, u, v);
                let pc = m.camera_from_mark * nalgebra::Point3::from(p);
                let nc = m.camera_from_mark.rotation * nrm;
                if nc.dot(&pc.coords) >= 0.0 {
                    continue;
                }
                let Some(px) = self.camera.project(&pc.coords) else {
                    continue;
                };
                if !self.camera.in_image(&px, 0.0) {
                    continue;
                }
                if occluders.iter().any(|o| inside_convex(&o.polygon_px, px)) {
                    continue;
                }
                seen += 1;
            }
        }
        let q = mark::QR_HALF * s;
        let corners = [(-q, q), (q, q), (q, -q), (-q, -q)];
        let pts: Vec<Option<Point2<f64>>> = corners
            .iter()
            .map(|&(u, v)| {
                let (p, _) = Self::surface_point_m(m, u, v);
                self.camera
                    .project(&(m.camera_from_mark * nalgebra::Point3::from(p)).coords)
            })
            .collect();
        let mut area = 0.0;
        if pts.iter().all(|p| p.is_some()) {
            for k in 0..4 {
                let (a, b) = (
                    pts[k].unwrap_or_default(),
                    pts[(k + 1) % 4].unwrap_or_default(),
                );
                area += a.x * b.y - b.x * a.y;
            }
        }
        let area = (area / 2.0).abs();
        let mut min_side = f64::INFINITY;
        for k in 0..4 {
            match (pts[k], pts[(k + 1) % 4]) {
                (Some(a), Some(b)) => min_side = min_side.min((a - b).norm()),
                _ => min_side = 0.0,
            }
        }
        MarkTruth {
            camera_from_mark: m.camera_from_mark,
            visible_fraction: if total == 0 {
                0.0
            } else {
                seen as f64 / total as f64
            },
            px_per_module: min_side / m.texture.modules as f64,
            px_per_module_area: area.sqrt() / m.texture.modules as f64,
            view_angle_rad: perception::geometry::view_angle(&m.camera_from_mark),
        }
    }

    /// Project a mark's print outline to a pixel bounding box (x0, y0, x1, y1), clamped.
    fn bbox(&self, m: &SceneMark) -> Option<(usize, usize, usize, usize)> {
        let half = m.texture.printed_side_m / 2.0;
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        let n = 12;
        let mut any = false;
        for i in 0..=n {
            for j in 0..=n {
                let u = (i as f64 / n as f64 * 2.0 - 1.0) * half;
                let v = (j as f64 / n as f64 * 2.0 - 1.0) * half;
                let (p, _) = Self::surface_point_m(m, u, v);
                let pc = m.camera_from_mark * nalgebra::Point3::from(p);
                if let Some(px) = self.camera.project(&pc.coords) {
                    any = true;
                    x0 = x0.min(px.x);
                    y0 = y0.min(px.y);
                    x1 = x1.max(px.x);
                    y1 = y1.max(px.y);
                }
            }
        }
        if !any {
            return None;
        }
        let (w, h) = (self.camera.width_px as f64, self.camera.height_px as f64);
        let x0 = (x0 - 4.0).clamp(0.0, w - 1.0) as usize;
        let y0 = (y0 - 4.0).clamp(0.0, h - 1.0) as usize;
        let x1 = (x1 + 4.0).clamp(0.0, w - 1.0) as usize;
        let y1 = (y1 + 4.0).clamp(0.0, h - 1.0) as usize;
        Some((x0, y0, x1, y1))
    }

    /// Render a scene.
    /// One row `y` of the mark layer over the background already in `row` (`3 * width`).
    fn render_row(
        &self,
        scene: &Scene,
        boxes: &[Option<(usize, usize, usize, usize)>],
        inverses: &[Pose],
        y: usize,
        row: &mut [f32],
    ) {
        let w = self.camera.width_px as usize;
        for x in 0..w {
            let relevant = boxes
                .iter()
                .flatten()
                .any(|b| x >= b.0 && x <= b.2 && y >= b.1 && y <= b.3);
            if !relevant {
                continue;
            }
            let mut acc = [0f32; 3];
            let bg = [row[3 * x], row[3 * x + 1], row[3 * x + 2]];
            for sy in 0..2 {
                for sx in 0..2 {
                    let r = self.rays[(2 * y + sy) * 2 * w + 2 * x + sx];
                    let dir = Vector3::new(r[0], r[1], 1.0);
                    let mut best: Option<(f64, [f32; 3])> = None;
                    for (m, inv) in scene.marks.iter().zip(inverses) {
                        if let Some((t, c)) = Self::hit(m, inv, &dir)
                            && best.is_none_or(|b| t < b.0)
                        {
                            best = Some((t, c));
                        }
                    }
                    let c = best.map(|b| b.1).unwrap_or(bg);
                    for k in 0..3 {
                        acc[k] += c[k];
                    }
                }
            }
            for k in 0..3 {
                row[3 * x + k] = acc[k] / 4.0;
            }
        }
    }

    pub fn render(&self, scene: &Scene) -> Frame {
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let mut rng = StdRng::seed_from_u64(scene.seed);
        let mut img = background(w, h, &mut rng);
        let boxes: Vec<_> = scene.marks.iter().map(|m| self.bbox(m)).collect();
        // Hoisted out of the per-ray loop (the same numbers, computed once per mark).
        let inverses: Vec<Pose> = scene
            .marks
            .iter()
            .map(|m| m.camera_from_mark.inverse())
            .collect();
        // Rows in parallel bands (the frame is the only work in flight while it renders).
        let bands = RENDER_THREADS.min(h.max(1));
        let rows_per_band = h.div_ceil(bands);
        std::thread::scope(|scope| {
            for (band, chunk) in img.chunks_mut(3 * w * rows_per_band).enumerate() {
                let (boxes, inverses) = (&boxes, &inverses);
                scope.spawn(move || {
                    let y0 = band * rows_per_band;
                    for (dy, row) in chunk.chunks_mut(3 * w).enumerate() {
                        self.render_row(scene, boxes, inverses, y0 + dy, row);
                    }
                });
            }
        });
        for o in &scene.occluders {
            fill_convex(&mut img, w, h, &o.polygon_px, o.colour);
        }
        let e = scene.effects;
        // Light (before the optics), then blur, then sensor noise.
        for y in 0..h {
            for x in 0..w {
                let g = e.light_gain
                    * (1.0
                        + e.light_gradient[0] * (2.0 * x as f64 / w as f64 - 1.0)
                        + e.light_gradient[1] * (2.0 * y as f64 / h as f64 - 1.0));
                for k in 0..3 {
                    img[3 * (y * w + x) + k] *= (g * e.colour_gain[k]).max(0.0) as f32;
                }
            }
        }
        if e.blur_sigma_px > 0.05 {
            gaussian_blur(&mut img, w, h, e.blur_sigma_px);
        }
        let noise = Normal::new(0.0f32, e.noise_sigma.max(0.0) as f32).ok();
        let mut out = RgbImage::new(w as u32, h as u32);
        for (i, px) in out.pixels_mut().enumerate() {
            let mut c = [0u8; 3];
            for k in 0..3 {
                let n = match &noise {
                    Some(d) if e.noise_sigma > 0.0 => d.sample(&mut rng),
                    _ => 0.0,
                };
                c[k] = (img[3 * i + k] + n).round().clamp(0.0, 255.0) as u8;
            }
            *px = Rgb(c);
        }
        let truth = scene
            .marks
            .iter()
            .map(|m| self.truth(m, &scene.occluders))
            .collect();
        Frame { image: out, truth }
    }
}

/// Colour that is not magenta-like (so the background does not hold marks).
pub fn random_plain_colour(rng: &mut StdRng) -> [u8; 3] {
    loop {
        let c = [
            rng.random_range(20..=235u8),
            rng.random_range(20..=235u8),
            rng.random_range(20..=235u8),
        ];
        let mx = c[0].max(c[1]).max(c[2]) as f64;
        let score = (c[0].min(c[2]) as f64 - c[1] as f64) / mx;
        if score < 0.12 {
            return c;
        }
    }
}

fn background(w: usize, h: usize, rng: &mut StdRng) -> Vec<f32> {
    let base = rng.random_range(90.0..200.0f32);
    let mut img = vec![base; 3 * w * h];
    let n = rng.random_range(6..16);
    for _ in 0..n {
        let c = random_plain_colour(rng);
        let x0 = rng.random_range(0..w);
        let y0 = rng.random_range(0..h);
        let x1 = (x0 + rng.random_range(20..(w / 2).max(21))).min(w);
        let y1 = (y0 + rng.random_range(20..(h / 2).max(21))).min(h);
        for y in y0..y1 {
            for x in x0..x1 {
                for k in 0..3 {
                    img[3 * (y * w + x) + k] = c[k] as f32;
                }
            }
        }
    }
    img
}

fn inside_convex(poly: &[[f64; 2]], p: Point2<f64>) -> bool {
    if poly.len() < 3 {
        return false;
    }
    let mut sign = 0.0;
    for i in 0..poly.len() {
        let a = poly[i];
        let b = poly[(i + 1) % poly.len()];
        let cross = (b[0] - a[0]) * (p.y - a[1]) - (b[1] - a[1]) * (p.x - a[0]);
        if cross.abs() < 1e-12 {
            continue;
        }
        if sign == 0.0 {
            sign = cross.signum();
        } else if cross.signum() != sign {
            return false;
        }
    }
    true
}

fn fill_convex(img: &mut [f32], w: usize, h: usize, poly: &[[f64; 2]], colour: [u8; 3]) {
    if poly.len() < 3 {
        return;
    }
    let y0 = poly
        .iter()
        .map(|p| p[1])
        .fold(f64::INFINITY, f64::min)
        .max(0.0) as usize;
    let y1 = (poly
        .iter()
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max)
        .min(h as f64 - 1.0))
    .max(0.0) as usize;
    let x0 = poly
        .iter()
        .map(|p| p[0])
        .fold(f64::INFINITY, f64::min)
        .max(0.0) as usize;
    let x1 = (poly
        .iter()
        .map(|p| p[0])
        .fold(f64::NEG_INFINITY, f64::max)
        .min(w as f64 - 1.0))
    .max(0.0) as usize;
    for y in y0..=y1.min(h - 1) {
        for x in x0..=x1.min(w - 1) {
            if inside_convex(poly, Point2::new(x as f64, y as f64)) {
                for k in 0..3 {
                    img[3 * (y * w + x) + k] = colour[k] as f32;
                }
            }
        }
    }
}

fn gaussian_blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    for v in k.iter_mut() {
        *v /= s;
    }
    let mut tmp = vec![0f32; img.len()];
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for (i, kv) in k.iter().enumerate() {
                let xx = (x as isize + i as isize - r).clamp(0, w as isize - 1) as usize;
                for c in 0..3 {
                    acc[c] += kv * img[3 * (y * w + xx) + c];
                }
            }
            tmp[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&acc);
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for (i, kv) in k.iter().enumerate() {
                let yy = (y as isize + i as isize - r).clamp(0, h as isize - 1) as usize;
                for c in 0..3 {
                    acc[c] += kv * tmp[3 * (yy * w + x) + c];
                }
            }
            img[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&acc);
        }
    }
}

/// A random generator seeded for one frame (helper for tests and benchmarks).
pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}
