//! The virtual hand camera: renders printed marks (the generator's own raster) on planes
//! and cylinders into a pinhole camera with OpenCV lens distortion, at a given pose and
//! zoom, with optical blur, sensor noise, uneven light, colour shift and occluders, and
//! returns the exact ground truth. Seeded: the same scene renders the same image.

pub mod cli;
mod noise;
mod reference;
pub mod texture_cache;

use image::RgbImage;
use nalgebra::{Point2, Vector3};
use perception::camera::Camera;
use perception::geometry::Pose;
use perception::mark::{self, MarkDesign};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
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

    /// Bilinear sample of the print at (u, v) on the mark, metres; `None` off the print.
    /// The same numbers as `sample_reference` (`floor` replaced by a cast that gives the
    /// same index for every coordinate that passes the range check, rows read directly).
    #[inline]
    fn sample(&self, u_m: f64, v_m: f64) -> Option<[f32; 3]> {
        let (fx, fy) = self.texel_coords(u_m, v_m)?;
        Some(self.sample_at(fx, fy))
    }

    /// Texel coordinates of (u, v) on the print; `None` off it.
    #[inline]
    fn texel_coords(&self, u_m: f64, v_m: f64) -> Option<(f64, f64)> {
        let n = self.image.width() as f64;
        let fx = (u_m / self.printed_side_m + 0.5) * n - 0.5;
        let fy = (0.5 - v_m / self.printed_side_m) * n - 0.5;
        if fx < -0.5 || fy < -0.5 || fx > n - 0.5 || fy > n - 0.5 {
            return None;
        }
        Some((fx, fy))
    }

    /// The bilinear sample at texel coordinates from `texel_coords`.
    #[inline]
    fn sample_at(&self, fx: f64, fy: f64) -> [f32; 3] {
        let (w, h) = (self.image.width() as usize, self.image.height() as usize);
        // fx >= -0.5: floor(fx) clamped to 0 is the saturating cast.
        let x0 = (fx as usize).min(w - 1);
        let y0 = (fy as usize).min(w - 1);
        let ax = (fx - x0 as f64).clamp(0.0, 1.0) as f32;
        let ay = (fy - y0 as f64).clamp(0.0, 1.0) as f32;
        let x1 = (x0 + 1).min(w - 1);
        let y1 = (y0 + 1).min(h - 1);
        let raw = self.image.as_raw();
        let (r0, r1) = (3 * y0 * w, 3 * y1 * w);
        let a = &raw[r0 + 3 * x0..r0 + 3 * x0 + 3];
        let b = &raw[r0 + 3 * x1..r0 + 3 * x1 + 3];
        let c = &raw[r1 + 3 * x0..r1 + 3 * x0 + 3];
        let d = &raw[r1 + 3 * x1..r1 + 3 * x1 + 3];
        let mut out = [0f32; 3];
        for k in 0..3 {
            let top = a[k] as f32 * (1.0 - ax) + b[k] as f32 * ax;
            let bot = c[k] as f32 * (1.0 - ax) + d[k] as f32 * ax;
            out[k] = top * (1.0 - ay) + bot * ay;
        }
        out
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
    /// Smallest and largest y of the rays in each sub-sample row (2H).
    row_b: Vec<(f64, f64)>,
}

const SS_OFF: [f64; 2] = [-0.25, 0.25];

/// Threads a frame is rendered on.
const RENDER_THREADS: usize = 2;

impl VirtualCamera {
    pub fn new(camera: Camera) -> Self {
        let (w, h) = (camera.width_px as usize, camera.height_px as usize);
        // Sub-sample rows shared out over the render threads (each ray on its own).
        let mut rays = vec![[0f64; 2]; 4 * w * h];
        interleaved(&mut rays, 2 * w.max(1), RENDER_THREADS, |y, row| {
            for (x, ray) in row.iter_mut().enumerate() {
                let u = (x / 2) as f64 + SS_OFF[x % 2];
                let v = (y / 2) as f64 + SS_OFF[y % 2];
                let (a, b) = camera.undistort_px(u, v);
                *ray = [a, b];
            }
        });
        let row_b = rays
            .chunks(2 * w)
            .map(|r| {
                r.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                        (lo.min(p[1]), hi.max(p[1]))
                    })
            })
            .collect();
        VirtualCamera {
            camera,
            rays,
            row_b,
        }
    }

    /// The same camera zoomed by `factor` (focal length scaled).
    pub fn zoomed(&self, factor: f64) -> Self {
        let mut c = self.camera;
        c.fx_px *= factor;
        c.fy_px *= factor;
        VirtualCamera::new(c)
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

    /// Render a scene: the mark layer over a cluttered background, occluders, light, blur
    /// and sensor noise. The same image as [`VirtualCamera::render_reference`], bit for
    /// bit (the same arithmetic on every value), faster: each mark is tested only by rays
    /// that can reach it, rows are interleaved over the render threads with occluders, light
    /// and the horizontal blur done per row, the vertical blur and the quantisation per row
    /// after them with the noise of the row ([`noise::row_noise`]), and the large buffers
    /// reused from frame to frame.
    pub fn render(&self, scene: &Scene) -> Frame {
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let mut rng = StdRng::seed_from_u64(scene.seed);
        let e = scene.effects;
        let mut scratch = SCRATCH.with(|s| s.take());
        scratch.img.resize(3 * w * h, 0.0);
        background(&mut scratch.img, w, h, &mut rng);
        let boxes: Vec<_> = scene.marks.iter().flat_map(|m| self.bbox(m)).collect();
        let marks: Vec<Prepared> = scene.marks.iter().map(Prepared::new).collect();
        let occluders: Vec<OccluderSpan> = scene
            .occluders
            .iter()
            .filter_map(|o| OccluderSpan::new(o, w, h))
            .collect();
        let light = Light::new(&e, w, h);
        let kernel = (e.blur_sigma_px > 0.05).then(|| blur_kernel(e.blur_sigma_px));
        let Scratch { mut img, mut tmp } = scratch;
        if kernel.is_some() {
            tmp.resize(3 * w * h, 0.0);
        }
        let mut out = vec![0u8; 3 * w * h];
        let threads = RENDER_THREADS.clamp(1, h.div_ceil(ROWS_PER_CHUNK).max(1));
        {
            // Marks, occluders, light and the horizontal blur: row by row.
            let row_work =
                |y: usize, row: &mut [f32], tmp_row: Option<&mut [f32]>, pad: &mut Vec<f32>| {
                    self.mark_row(&marks, &boxes, y, row);
                    for o in &occluders {
                        o.fill_row(y, row);
                    }
                    light.apply_row(y, row);
                    if let (Some(k), Some(t)) = (kernel.as_deref(), tmp_row) {
                        blur_row(row, t, k, pad);
                    }
                };
            std::thread::scope(|scope| {
                let mut work: Vec<Vec<RowJob>> = (0..threads).map(|_| Vec::new()).collect();
                let mut tmp_chunks = if kernel.is_some() {
                    Some(tmp.chunks_mut(3 * w * ROWS_PER_CHUNK))
                } else {
                    None
                };
                for (i, chunk) in img.chunks_mut(3 * w * ROWS_PER_CHUNK).enumerate() {
                    let t = tmp_chunks.as_mut().and_then(|c| c.next());
                    work[i % threads].push((i * ROWS_PER_CHUNK, chunk, t));
                }
                let run = |jobs: Vec<RowJob>| {
                    let mut pad = Vec::new();
                    for (y0, chunk, t) in jobs {
                        match t {
                            Some(t) => {
                                for (dy, (row, trow)) in
                                    chunk.chunks_mut(3 * w).zip(t.chunks_mut(3 * w)).enumerate()
                                {
                                    row_work(y0 + dy, row, Some(trow), &mut pad);
                                }
                            }
                            None => {
                                for (dy, row) in chunk.chunks_mut(3 * w).enumerate() {
                                    row_work(y0 + dy, row, None, &mut pad);
                                }
                            }
                        }
                    }
                };
                let mut work = work.into_iter();
                let mine = work.next().unwrap_or_default();
                for jobs in work {
                    scope.spawn(move || run(jobs));
                }
                run(mine);
            });
            // Vertical blur, noise and quantisation: row by row.
            let (img, tmp) = (&img, &tmp);
            let sigma = e.noise_sigma as f32;
            std::thread::scope(|scope| {
                let mut work: Vec<Vec<(usize, &mut [u8])>> =
                    (0..threads).map(|_| Vec::new()).collect();
                for (i, chunk) in out.chunks_mut(3 * w * ROWS_PER_CHUNK).enumerate() {
                    work[i % threads].push((i * ROWS_PER_CHUNK, chunk));
                }
                let run = |jobs: Vec<(usize, &mut [u8])>| {
                    let mut acc = vec![0f32; 3 * w];
                    let mut nrow = vec![0f32; 3 * w];
                    for (y0, chunk) in jobs {
                        for (dy, orow) in chunk.chunks_mut(3 * w).enumerate() {
                            let y = y0 + dy;
                            let src: &[f32] = match kernel.as_deref() {
                                Some(k) => {
                                    blur_column_row(tmp, w, h, y, k, &mut acc);
                                    &acc
                                }
                                None => &img[3 * w * y..3 * w * (y + 1)],
                            };
                            noise::row_noise(scene.seed, y, sigma, &mut nrow);
                            for ((o, v), n) in orow.iter_mut().zip(src).zip(&nrow) {
                                *o = quantise(v + n);
                            }
                        }
                    }
                };
                let mut work = work.into_iter();
                let mine = work.next().unwrap_or_default();
                for jobs in work {
                    scope.spawn(move || run(jobs));
                }
                run(mine);
            });
        }
        SCRATCH.with(|s| s.replace(Scratch { img, tmp }));
        let image = RgbImage::from_raw(w as u32, h as u32, out).expect("image size");
        let truth = scene
            .marks
            .iter()
            .map(|m| self.truth(m, &scene.occluders))
            .collect();
        Frame { image, truth }
    }

    /// The mark layer of row `y` over the background already in `row` (`3 * width`): every
    /// pixel inside some mark's box gets the mean of its 2x2 sub-sample rays, each the
    /// nearest mark hit or the background.
    fn mark_row(
        &self,
        marks: &[Prepared],
        boxes: &[(usize, usize, usize, usize)],
        y: usize,
        row: &mut [f32],
    ) {
        let w = self.camera.width_px as usize;
        // The pixels of this row inside any box, as sorted, merged spans.
        let mut spans: Vec<(usize, usize)> = boxes
            .iter()
            .filter(|b| y >= b.1 && y <= b.3)
            .map(|b| (b.0, b.2))
            .collect();
        if spans.is_empty() {
            return;
        }
        spans.sort_unstable();
        let mut merged: Vec<(usize, usize)> = Vec::with_capacity(spans.len());
        for (a, b) in spans {
            match merged.last_mut() {
                Some(last) if a <= last.1 + 1 => last.1 = last.1.max(b),
                _ => merged.push((a, b)),
            }
        }
        // The marks some ray of this row can reach.
        let (b_lo, b_hi) = (
            self.row_b[2 * y].0.min(self.row_b[2 * y + 1].0),
            self.row_b[2 * y].1.max(self.row_b[2 * y + 1].1),
        );
        let active: Vec<&Prepared> = marks
            .iter()
            .filter(|m| m.cull.is_none_or(|c| c[3] >= b_lo && c[2] <= b_hi))
            .collect();
        let rows = [
            &self.rays[2 * y * 2 * w..(2 * y + 1) * 2 * w],
            &self.rays[(2 * y + 1) * 2 * w..(2 * y + 2) * 2 * w],
        ];
        for (x0, x1) in merged {
            for x in x0..=x1.min(w - 1) {
                let px = &mut row[3 * x..3 * x + 3];
                let bg = [px[0], px[1], px[2]];
                let mut acc = [0f32; 3];
                for ray_row in rows {
                    for r in &ray_row[2 * x..2 * x + 2] {
                        // The nearest hit (the first of equals, as the reference keeps
                        // it), then the colour of that one only.
                        let mut best: Option<(f64, usize, Hit)> = None;
                        for (i, m) in active.iter().enumerate() {
                            if let Some(c) = m.cull
                                && (r[0] < c[0] || r[0] > c[1] || r[1] < c[2] || r[1] > c[3])
                            {
                                continue;
                            }
                            if let Some((t, h)) = m.intersect(r[0], r[1])
                                && best.is_none_or(|b| t < b.0)
                            {
                                best = Some((t, i, h));
                            }
                        }
                        let c = match best {
                            Some((_, i, h)) => active[i].shade(&h),
                            None => bg,
                        };
                        for k in 0..3 {
                            acc[k] += c[k];
                        }
                    }
                }
                for k in 0..3 {
                    px[k] = acc[k] / 4.0;
                }
            }
        }
    }
}

/// `f(i, chunk)` for every `chunk_len` chunk of `buf` (the last may be shorter), the
/// chunks dealt out in turn to `threads` threads (this one among them).
fn interleaved<T: Send>(
    buf: &mut [T],
    chunk_len: usize,
    threads: usize,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    let threads = threads.max(1);
    std::thread::scope(|scope| {
        let mut shares: Vec<Vec<(usize, &mut [T])>> = (0..threads).map(|_| Vec::new()).collect();
        for (i, chunk) in buf.chunks_mut(chunk_len.max(1)).enumerate() {
            shares[i % threads].push((i, chunk));
        }
        let f = &f;
        let mut shares = shares.into_iter();
        let mine = shares.next().unwrap_or_default();
        for share in shares {
            scope.spawn(move || share.into_iter().for_each(|(i, c)| f(i, c)));
        }
        mine.into_iter().for_each(|(i, c)| f(i, c));
    });
}

/// Rows from `y` on: image rows and, with blur, the rows of the horizontal pass.
type RowJob<'a> = (usize, &'a mut [f32], Option<&'a mut [f32]>);

/// Rows per unit of work handed to a render thread (units interleave over the threads).
const ROWS_PER_CHUNK: usize = 8;

/// Buffers kept between frames by each thread that renders (3 × width × height floats).
#[derive(Default)]
struct Scratch {
    img: Vec<f32>,
    tmp: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::Cell<Scratch> = std::cell::Cell::new(Scratch::default());
}

/// A mark ready for the frame's rays: `mark_from_camera`, and the rectangle in the
/// camera's z = 1 plane outside which no ray can hit it.
struct Prepared<'a> {
    mark: &'a SceneMark,
    /// The rotation of `mark_from_camera`, applied as the reference does (bit for bit: two
    /// marks on one cylinder meet at equal depths, and the nearer by a last bit wins).
    rot: nalgebra::UnitQuaternion<f64>,
    o: Vector3<f64>,
    /// [x_min, x_max, y_min, y_max] of the rays (z = 1) that may hit; `None`: any ray.
    cull: Option<[f64; 4]>,
    /// Cylinder: beyond this |v| (m) no point is on the print.
    print_v_max: f64,
    /// Cylinder: a point with |x| > this × (z + r) is off the print (`None`: the print
    /// wraps half the cylinder or more).
    print_tan_max: Option<f64>,
}

impl<'a> Prepared<'a> {
    fn new(mark: &'a SceneMark) -> Self {
        let inv = mark.camera_from_mark.inverse();
        // Everything `hit` can return lies in this box of the mark frame: the print and
        // the body on the plane z = 0, or the cylinder's whole span of its body height.
        let grow = 1.0 + 1e-6;
        let corners: Vec<Vector3<f64>> = match mark.shape {
            Shape::Plane => {
                let s = (mark.texture.printed_side_m / 2.0).max(mark.body_half_m) * grow;
                [(-s, -s), (s, -s), (s, s), (-s, s)]
                    .iter()
                    .map(|&(x, y)| Vector3::new(x, y, 0.0))
                    .collect()
            }
            Shape::Cylinder { radius_m: r } => {
                let (r, hy) = (r.abs() * grow, mark.body_half_m.abs() * grow);
                let mut c = Vec::with_capacity(8);
                for x in [-r, r] {
                    for y in [-hy, hy] {
                        for z in [(grow - 1.0) * r, -2.0 * r] {
                            c.push(Vector3::new(x, y, z));
                        }
                    }
                }
                c
            }
        };
        // In front of the camera, the box's image is inside the hull of its corners'.
        let mut cull = Some([
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ]);
        for p in &corners {
            let q = mark.camera_from_mark * nalgebra::Point3::from(*p);
            if q.z.is_nan() || q.z <= 1e-6 || !q.x.is_finite() || !q.y.is_finite() {
                cull = None;
                break;
            }
            if let Some(c) = cull.as_mut() {
                let (a, b) = (q.x / q.z, q.y / q.z);
                c[0] = c[0].min(a);
                c[1] = c[1].max(a);
                c[2] = c[2].min(b);
                c[3] = c[3].max(b);
            }
        }
        let cull = cull.map(|c| {
            let m = 1e-9 + 1e-6 * ((c[1] - c[0]).abs() + (c[3] - c[2]).abs());
            [c[0] - m, c[1] + m, c[2] - m, c[3] + m]
        });
        // `sample` finds a point off the print when |u| or |v| > side / 2 (fx, fy out of
        // range); with a margin of 1e-7 no rounding can make these bounds disagree.
        let half = mark.texture.printed_side_m / 2.0;
        let print_tan_max = match mark.shape {
            Shape::Cylinder { radius_m: r } if r > 0.0 => {
                let phi = half / r * (1.0 + 1e-7) + 1e-12;
                (phi < 1.5).then(|| phi.tan() * (1.0 + 1e-7))
            }
            _ => None,
        };
        Prepared {
            mark,
            rot: inv.rotation,
            o: inv.translation.vector,
            cull,
            print_v_max: half * (1.0 + 1e-7) + 1e-12,
            print_tan_max,
        }
    }

    /// Where the ray (x, y, 1) meets the mark (its print or its body), without the colour:
    /// the same decisions as the reference's hit, so the same nearest mark wins.
    #[inline]
    fn intersect(&self, x: f64, y: f64) -> Option<(f64, Hit)> {
        let m = self.mark;
        let o = self.o;
        let d = self.rot * Vector3::new(x, y, 1.0);
        match m.shape {
            Shape::Plane => {
                let (t, p) = ray_meets_plane(&o, &d)?;
                if let Some((fx, fy)) = m.texture.texel_coords(p.x, p.y) {
                    return Some((t, Hit::Print(fx, fy)));
                }
                if p.x.abs() < m.body_half_m && p.y.abs() < m.body_half_m {
                    return Some((t, Hit::Body));
                }
                None
            }
            Shape::Cylinder { radius_m: r } => {
                let (t, p) = ray_meets_cylinder(&o, &d, r, m.body_half_m)?;
                Some((t, Hit::Cylinder(p)))
            }
        }
    }

    /// The colour where `intersect` hit.
    #[inline]
    fn shade(&self, h: &Hit) -> [f32; 3] {
        let m = self.mark;
        let b = m.body_colour;
        let body = [b[0] as f32, b[1] as f32, b[2] as f32];
        match *h {
            Hit::Print(fx, fy) => m.texture.sample_at(fx, fy),
            Hit::Body => body,
            Hit::Cylinder(p) => {
                let Shape::Cylinder { radius_m: r } = m.shape else {
                    return body;
                };
                // Off the print for sure (with a margin far above rounding): the body,
                // without the arc tangent the reference spends to find that out.
                if p.y.abs() > self.print_v_max {
                    return body;
                }
                if let Some(tan_max) = self.print_tan_max {
                    let q = p.z + r;
                    if q < 0.0 || p.x.abs() > tan_max * q {
                        return body;
                    }
                }
                let phi = p.x.atan2(p.z + r);
                m.texture.sample(r * phi, p.y).unwrap_or(body)
            }
        }
    }
}

/// Where a ray met a mark.
#[derive(Debug, Clone, Copy)]
enum Hit {
    /// On a plane mark's print, at these texel coordinates.
    Print(f64, f64),
    /// On a plane mark's body around the print.
    Body,
    /// On a cylinder mark's surface (mark frame).
    Cylinder(Vector3<f64>),
}

/// An occluder's pixel box, as `fill_convex` scans it.
struct OccluderSpan<'a> {
    poly: &'a [[f64; 2]],
    colour: [u8; 3],
    x: (usize, usize),
    y: (usize, usize),
}

impl<'a> OccluderSpan<'a> {
    fn new(o: &'a Occluder, w: usize, h: usize) -> Option<Self> {
        let poly = &o.polygon_px;
        if poly.len() < 3 {
            return None;
        }
        let (x0, x1, y0, y1) = convex_scan_box(poly, w, h);
        Some(OccluderSpan {
            poly,
            colour: o.colour,
            x: (x0, x1),
            y: (y0, y1),
        })
    }

    fn fill_row(&self, y: usize, row: &mut [f32]) {
        if y < self.y.0 || y > self.y.1 {
            return;
        }
        for x in self.x.0..=self.x.1 {
            if inside_convex(self.poly, Point2::new(x as f64, y as f64)) {
                for k in 0..3 {
                    row[3 * x + k] = self.colour[k] as f32;
                }
            }
        }
    }
}

/// The light's gain per pixel, as the reference computes it, split into its x and y terms.
struct Light {
    gain: f64,
    colour: [f64; 3],
    gx: Vec<f64>,
    gy: Vec<f64>,
}

impl Light {
    fn new(e: &Effects, w: usize, h: usize) -> Self {
        Light {
            gain: e.light_gain,
            colour: e.colour_gain,
            gx: (0..w)
                .map(|x| e.light_gradient[0] * (2.0 * x as f64 / w as f64 - 1.0))
                .collect(),
            gy: (0..h)
                .map(|y| e.light_gradient[1] * (2.0 * y as f64 / h as f64 - 1.0))
                .collect(),
        }
    }

    fn apply_row(&self, y: usize, row: &mut [f32]) {
        let gy = self.gy[y];
        for (px, gx) in row.chunks_exact_mut(3).zip(&self.gx) {
            let g = self.gain * (1.0 + gx + gy);
            for (v, c) in px.iter_mut().zip(&self.colour) {
                *v *= (g * c).max(0.0) as f32;
            }
        }
    }
}

/// `round` then clamp to 0..=255, as `(v.round().clamp(0.0, 255.0)) as u8` (without the
/// library call).
#[inline]
fn quantise(v: f32) -> u8 {
    let c = v.clamp(0.0, 255.0);
    let t = c as u32;
    (t + u32::from(c - t as f32 >= 0.5)) as u8
}

/// Where the ray `o + t·d` (mark frame) meets the plane z = 0 of a flat mark, in front of
/// the camera: `t` and the point. Shared by the renderer and its reference.
#[inline]
pub(super) fn ray_meets_plane(o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
    if d.z.abs() < 1e-12 {
        return None;
    }
    let t = -o.z / d.z;
    if t <= 0.0 {
        return None;
    }
    Some((t, o + d * t))
}

/// Where the ray `o + t·d` (mark frame) first meets a mark on a cylinder of radius `r` whose
/// axis runs along y through (0, 0, −r), within `half_height_m` of the axis' middle: `t` and
/// the point. The renderer and its reference share it, so both decide every pixel alike.
#[inline]
pub(super) fn ray_meets_cylinder(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    r: f64,
    half_height_m: f64,
) -> Option<(f64, Vector3<f64>)> {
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
    if p.y.abs() > half_height_m {
        return None;
    }
    Some((t, p))
}

/// The normalised Gaussian taps of `gaussian_blur`.
fn blur_kernel(sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    for v in k.iter_mut() {
        *v /= s;
    }
    k
}

/// Horizontal pass of `gaussian_blur` over one row (edge pixels repeated), same sums.
fn blur_row(row: &[f32], out: &mut [f32], k: &[f32], pad: &mut Vec<f32>) {
    let w = row.len() / 3;
    let r = k.len() / 2;
    pad.clear();
    for _ in 0..r {
        pad.extend_from_slice(&row[..3]);
    }
    pad.extend_from_slice(row);
    for _ in 0..r {
        pad.extend_from_slice(&row[3 * (w - 1)..]);
    }
    out.fill(0.0);
    for (i, kv) in k.iter().enumerate() {
        for (o, s) in out.iter_mut().zip(&pad[3 * i..3 * i + 3 * w]) {
            *o += kv * s;
        }
    }
}

/// Vertical pass of `gaussian_blur` for row `y` of `src` (`w × h`, edge rows repeated).
fn blur_column_row(src: &[f32], w: usize, h: usize, y: usize, k: &[f32], out: &mut [f32]) {
    let r = k.len() as isize / 2;
    out.fill(0.0);
    for (i, kv) in k.iter().enumerate() {
        let yy = (y as isize + i as isize - r).clamp(0, h as isize - 1) as usize;
        for (o, s) in out.iter_mut().zip(&src[3 * w * yy..3 * w * (yy + 1)]) {
            *o += kv * s;
        }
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

/// The cluttered background into `img` (`3 * w * h`).
fn background(img: &mut [f32], w: usize, h: usize, rng: &mut StdRng) {
    let base = rng.random_range(90.0..200.0f32);
    img.fill(base);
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

/// The pixel box `fill_convex` scans for a polygon (x0, x1, y0, y1), inclusive.
fn convex_scan_box(poly: &[[f64; 2]], w: usize, h: usize) -> (usize, usize, usize, usize) {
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
    (x0, x1.min(w - 1), y0, y1.min(h - 1))
}

fn fill_convex(img: &mut [f32], w: usize, h: usize, poly: &[[f64; 2]], colour: [u8; 3]) {
    if poly.len() < 3 {
        return;
    }
    let (x0, x1, y0, y1) = convex_scan_box(poly, w, h);
    for y in y0..=y1 {
        for x in x0..=x1 {
            if inside_convex(poly, Point2::new(x as f64, y as f64)) {
                for k in 0..3 {
                    img[3 * (y * w + x) + k] = colour[k] as f32;
                }
            }
        }
    }
}

fn gaussian_blur(img: &mut [f32], w: usize, h: usize, sigma: f64) {
    let k = blur_kernel(sigma);
    let r = (k.len() / 2) as isize;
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

#[cfg(test)]
mod tests;
