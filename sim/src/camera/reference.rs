//! The straightforward renderer the optimised [`VirtualCamera::render`] must match: every
//! sub-sample ray of every pixel in any mark's box is tested against every mark (quaternion
//! rotation per ray), then occluders, light, blur and noise as whole-image passes. Kept for
//! the equivalence test and the frame-cost benchmark (`sim/benches/frame_cost.rs`).

use super::{
    Frame, MarkTexture, Scene, SceneMark, Shape, VirtualCamera, background, fill_convex,
    gaussian_blur,
};
use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use perception::geometry::Pose;
use rand::SeedableRng;
use rand::rngs::StdRng;

impl MarkTexture {
    #[inline]
    fn sample_reference(&self, u_m: f64, v_m: f64) -> Option<[f32; 3]> {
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

fn hit(m: &SceneMark, mark_from_camera: &Pose, dir: &Vector3<f64>) -> Option<(f64, [f32; 3])> {
    let o = mark_from_camera.translation.vector;
    let d = mark_from_camera.rotation * dir;
    let tex = &m.texture;
    match m.shape {
        Shape::Plane => {
            let (t, p) = super::ray_meets_plane(&o, &d)?;
            if let Some(c) = tex.sample_reference(p.x, p.y) {
                return Some((t, c));
            }
            if p.x.abs() < m.body_half_m && p.y.abs() < m.body_half_m {
                let b = m.body_colour;
                return Some((t, [b[0] as f32, b[1] as f32, b[2] as f32]));
            }
            None
        }
        Shape::Cylinder { radius_m: r } => {
            let (t, p) = super::ray_meets_cylinder(&o, &d, r, m.body_half_m)?;
            let phi = p.x.atan2(p.z + r);
            let u = r * phi;
            if let Some(c) = tex.sample_reference(u, p.y) {
                return Some((t, c));
            }
            let b = m.body_colour;
            Some((t, [b[0] as f32, b[1] as f32, b[2] as f32]))
        }
    }
}

impl VirtualCamera {
    /// One row `y` of the mark layer over the background already in `row` (`3 * width`).
    fn render_row_reference(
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
                        if let Some((t, c)) = hit(m, inv, &dir)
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

    /// The reference renderer (slow, simple); [`VirtualCamera::render`] gives the same image.
    #[doc(hidden)]
    pub fn render_reference(&self, scene: &Scene) -> Frame {
        let (w, h) = (
            self.camera.width_px as usize,
            self.camera.height_px as usize,
        );
        let mut rng = StdRng::seed_from_u64(scene.seed);
        let mut img = vec![0f32; 3 * w * h];
        background(&mut img, w, h, &mut rng);
        let boxes: Vec<_> = scene.marks.iter().map(|m| self.bbox(m)).collect();
        let inverses: Vec<Pose> = scene
            .marks
            .iter()
            .map(|m| m.camera_from_mark.inverse())
            .collect();
        for (y, row) in img.chunks_mut(3 * w).enumerate() {
            self.render_row_reference(scene, &boxes, &inverses, y, row);
        }
        for o in &scene.occluders {
            fill_convex(&mut img, w, h, &o.polygon_px, o.colour);
        }
        let e = scene.effects;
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
        let mut out = RgbImage::new(w as u32, h as u32);
        let mut noise = vec![0f32; 3 * w];
        for (y, row) in out.rows_mut().enumerate() {
            super::noise::row_noise(scene.seed, y, e.noise_sigma as f32, &mut noise);
            for (x, px) in row.enumerate() {
                let i = y * w + x;
                let mut c = [0u8; 3];
                for k in 0..3 {
                    c[k] = (img[3 * i + k] + noise[3 * x + k])
                        .round()
                        .clamp(0.0, 255.0) as u8;
                }
                *px = Rgb(c);
            }
        }
        let truth = scene
            .marks
            .iter()
            .map(|m| self.truth(m, &scene.occluders))
            .collect();
        Frame { image: out, truth }
    }
}
