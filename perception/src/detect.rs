//! Finding mark candidates by colour: magenta segmentation at half resolution, connected
//! components, convex hull, and the largest inscribed quadrilateral as coarse corners.

use image::RgbImage;
use nalgebra::Point2;

/// A magenta region that may be a mark's band.
#[derive(Debug, Clone)]
pub struct Candidate {
    /// Coarse outer corners in full-resolution pixels, in visual clockwise order (positive
    /// shoelace area in image coordinates); the first is arbitrary.
    pub quad: [Point2<f64>; 4],
    /// Pixels in the component (half resolution).
    pub pixels: usize,
    /// pixels / hull area: about 0.38 for a band, near 1 for a solid patch.
    pub fill_ratio: f64,
    /// Component touches the image border.
    pub touches_border: bool,
    /// Centre of the hull, full-resolution pixels.
    pub centre: Point2<f64>,
}

/// Magenta score of an RGB triple: (min(R, B) − G) / max(R, G, B).
#[inline]
pub fn magenta_score(r: f64, g: f64, b: f64) -> f64 {
    let mx = r.max(g).max(b).max(1.0);
    (r.min(b) - g) / mx
}

/// Threshold on [`magenta_score`] for a band pixel.
pub const MAGENTA_THRESHOLD: f64 = 0.3;

/// Find magenta components large enough to be a mark band.
pub fn find_candidates(img: &RgbImage, min_pixels: usize) -> Vec<Candidate> {
    let (w, h) = (img.width() as usize / 2, img.height() as usize / 2);
    let raw = img.as_raw();
    let fw = img.width() as usize;
    let mut mask = vec![false; w * h];
    for y in 0..h {
        let top = &raw[(2 * y) * fw * 3..(2 * y) * fw * 3 + 6 * w];
        let bot = &raw[(2 * y + 1) * fw * 3..(2 * y + 1) * fw * 3 + 6 * w];
        let row = &mut mask[y * w..(y + 1) * w];
        for ((m, a), b) in row
            .iter_mut()
            .zip(top.chunks_exact(6))
            .zip(bot.chunks_exact(6))
        {
            let r = a[0] as i32 + a[3] as i32 + b[0] as i32 + b[3] as i32;
            let g = a[1] as i32 + a[4] as i32 + b[1] as i32 + b[4] as i32;
            let bl = a[2] as i32 + a[5] as i32 + b[2] as i32 + b[5] as i32;
            // Integer form of magenta_score > 0.3 (MAGENTA_THRESHOLD) on the 2x2 sums.
            let mx = r.max(g).max(bl);
            *m = r.max(bl) > 4 * 30 && 10 * (r.min(bl) - g) > 3 * mx;
        }
    }
    let mut label = vec![u32::MAX; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    let mut next = 0u32;
    let mut row_ext = vec![(usize::MAX, usize::MAX); h];
    let mut touched: Vec<usize> = Vec::new();
    for start in 0..w * h {
        if !mask[start] || label[start] != u32::MAX {
            continue;
        }
        // Flood fill, tracking the extreme x of each row.
        let mut rows: Vec<(i32, i32, i32)> = Vec::new(); // (y, xmin, xmax), unsorted
        let mut count = 0usize;
        let mut border = false;
        stack.push(start);
        label[start] = next;
        touched.clear();
        while let Some(i) = stack.pop() {
            count += 1;
            let (x, y) = (i % w, i / w);
            if x == 0 || y == 0 || x == w - 1 || y == h - 1 {
                border = true;
            }
            let e = &mut row_ext[y];
            if e.0 == usize::MAX {
                *e = (x, x);
                touched.push(y);
            } else {
                e.0 = e.0.min(x);
                e.1 = e.1.max(x);
            }
            let mut push = |j: usize| {
                if mask[j] && label[j] == u32::MAX {
                    label[j] = next;
                    stack.push(j);
                }
            };
            if x > 0 {
                push(i - 1);
            }
            if x + 1 < w {
                push(i + 1);
            }
            if y > 0 {
                push(i - w);
            }
            if y + 1 < h {
                push(i + w);
            }
        }
        next += 1;
        for &y in &touched {
            let (a, b) = row_ext[y];
            rows.push((y as i32, a as i32, b as i32));
            row_ext[y] = (usize::MAX, usize::MAX);
        }
        if count < min_pixels {
            continue;
        }
        let mut pts: Vec<(f64, f64)> = Vec::with_capacity(rows.len() * 2);
        for (y, a, b) in rows {
            // Pixel extents (edges of the half-res pixels).
            pts.push((a as f64 - 0.5, y as f64 - 0.5));
            pts.push((a as f64 - 0.5, y as f64 + 0.5));
            pts.push((b as f64 + 0.5, y as f64 - 0.5));
            pts.push((b as f64 + 0.5, y as f64 + 0.5));
        }
        let hull = convex_hull(pts);
        if hull.len() < 4 {
            continue;
        }
        let area = polygon_area(&hull);
        if area < 1.0 {
            continue;
        }
        let Some(q) = max_quad(&hull) else { continue };
        // half-res pixel centre (x, y) covers full-res pixels 2x, 2x+1: centre at 2x + 0.5.
        let to_full = |p: (f64, f64)| Point2::new(2.0 * p.0 + 0.5, 2.0 * p.1 + 0.5);
        let mut quad = [to_full(q[0]), to_full(q[1]), to_full(q[2]), to_full(q[3])];
        if shoelace(&quad) < 0.0 {
            quad.swap(1, 3);
        }
        let cx = quad.iter().map(|p| p.x).sum::<f64>() / 4.0;
        let cy = quad.iter().map(|p| p.y).sum::<f64>() / 4.0;
        out.push(Candidate {
            quad,
            pixels: count,
            fill_ratio: count as f64 / area,
            touches_border: border,
            centre: Point2::new(cx, cy),
        });
    }
    out
}

fn shoelace(q: &[Point2<f64>; 4]) -> f64 {
    let mut s = 0.0;
    for i in 0..4 {
        let (a, b) = (q[i], q[(i + 1) % 4]);
        s += a.x * b.y - b.x * a.y;
    }
    s / 2.0
}

fn cross(o: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
}

fn convex_hull(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let mut lower: Vec<(f64, f64)> = Vec::new();
    for &p in &pts {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], p) <= 0.0 {
            lower.pop();
        }
        lower.push(p);
    }
    let mut upper: Vec<(f64, f64)> = Vec::new();
    for &p in pts.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], p) <= 0.0 {
            upper.pop();
        }
        upper.push(p);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

fn polygon_area(p: &[(f64, f64)]) -> f64 {
    let mut s = 0.0;
    for i in 0..p.len() {
        let (a, b) = (p[i], p[(i + 1) % p.len()]);
        s += a.0 * b.1 - b.0 * a.1;
    }
    (s / 2.0).abs()
}

fn quad_area(h: &[(f64, f64)], idx: [usize; 4]) -> f64 {
    polygon_area(&[h[idx[0]], h[idx[1]], h[idx[2]], h[idx[3]]])
}

/// Largest-area quadrilateral with vertices on the hull (coordinate ascent from the diameter).
fn max_quad(h: &[(f64, f64)]) -> Option<[(f64, f64); 4]> {
    let n = h.len();
    if n < 4 {
        return None;
    }
    let d2 = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2);
    let (mut bi, mut bk, mut best) = (0, 1, -1.0);
    for i in 0..n {
        for k in i + 1..n {
            let d = d2(h[i], h[k]);
            if d > best {
                best = d;
                bi = i;
                bk = k;
            }
        }
    }
    let mut idx = [bi, (bi + 1) % n, bk, (bk + 1) % n];
    // Initial j between bi..bk, l between bk..bi (cyclic).
    let farthest = |from: usize, to: usize, a: (f64, f64), b: (f64, f64)| {
        let mut best = (from, -1.0);
        let mut j = (from + 1) % n;
        while j != to {
            let c = cross(a, b, h[j]).abs();
            if c > best.1 {
                best = (j, c);
            }
            j = (j + 1) % n;
        }
        best.0
    };
    idx[1] = farthest(bi, bk, h[bi], h[bk]);
    idx[3] = farthest(bk, bi, h[bi], h[bk]);
    for _ in 0..4 {
        let mut changed = false;
        for c in 0..4 {
            let prev = idx[(c + 3) % 4];
            let nextc = idx[(c + 1) % 4];
            let mut j = (prev + 1) % n;
            let mut best_j = idx[c];
            let mut best_a = quad_area(h, idx);
            while j != nextc {
                let mut t = idx;
                t[c] = j;
                let a = quad_area(h, t);
                if a > best_a + 1e-9 {
                    best_a = a;
                    best_j = j;
                }
                j = (j + 1) % n;
            }
            if best_j != idx[c] {
                idx[c] = best_j;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut s = idx;
    s.sort();
    if s.windows(2).any(|w| w[0] == w[1]) {
        return None;
    }
    Some([h[idx[0]], h[idx[1]], h[idx[2]], h[idx[3]]])
}
