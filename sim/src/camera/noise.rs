//! Sensor noise: N(0, σ²) per channel value, drawn row by row from a generator seeded by
//! the frame's seed and the row, so any thread can draw any row and get the same values
//! (the renderer draws them where it quantises; its reference, row after row).
//!
//! Why not `Normal` over one `StdRng` stream: that is one sequential stream of 3·w·h draws
//! (0.9 M a frame at 640 × 480), the largest single cost of a frame after the marks — it
//! had a thread of its own and still held the frame up. Here a draw is a SplitMix64 step
//! shared by four values and a look-up in a table of the normal's quantiles.

use std::sync::OnceLock;

/// Bits of a uniform draw that pick a quantile (the table has 2^bits entries).
const BITS: u32 = 14;

/// Quantiles of the standard normal at (i + ½) / 2^BITS: equally likely values, the
/// largest ±4.0 σ (what is beyond carries 0.006 % of the mass); variance 0.9999.
fn quantiles() -> &'static [f32] {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let n = 1usize << BITS;
        (0..n)
            .map(|i| inverse_normal_cdf((i as f64 + 0.5) / n as f64) as f32)
            .collect()
    })
}

/// Φ⁻¹(p) for 0 < p < 1: Acklam's rational approximation (relative error < 1.2e-9, far
/// below what a 14-bit table resolves).
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383_577_518_672_69e2,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-03,
        3.224671290700398e-01,
        2.445134137142996e+00,
        3.754408661907416e+00,
    ];
    const LOW: f64 = 0.02425;
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// SplitMix64 (Steele, Lea, Flood 2014): one 64-bit draw a step, well mixed from any seed.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// Fills `out` with the noise of row `y` of the frame seeded `seed`, σ = `sigma` grey
/// levels (zero when `sigma` is not positive).
pub(super) fn row_noise(seed: u64, y: usize, sigma: f32, out: &mut [f32]) {
    if sigma.is_nan() || sigma <= 0.0 {
        out.fill(0.0);
        return;
    }
    let table = quantiles();
    // A distinct stream a row: the row goes through one mixing step before it is used.
    let mut rng = SplitMix64(seed ^ SplitMix64(y as u64 ^ 0x6A09_E667_F3BC_C908).next());
    let mask = (1u64 << BITS) - 1;
    for chunk in out.chunks_mut(4) {
        let bits = rng.next();
        for (k, v) in chunk.iter_mut().enumerate() {
            let i = ((bits >> (16 * k)) & mask) as usize;
            *v = table[i] * sigma;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_quantiles_are_those_of_the_standard_normal() {
        // Φ⁻¹ at a few textbook points.
        for (p, z) in [
            (0.5, 0.0),
            (0.975, 1.959964),
            (0.8413447, 1.0),
            (0.001, -3.090232),
        ] {
            assert!((inverse_normal_cdf(p) - z).abs() < 1e-5, "Φ⁻¹({p})");
        }
        let t = quantiles();
        assert!(t.windows(2).all(|w| w[0] < w[1]), "increasing");
        assert!((t[0] + t[t.len() - 1]).abs() < 1e-6, "symmetric");
    }

    #[test]
    fn row_noise_has_the_asked_sigma_and_no_mean() {
        let mut row = vec![0f32; 3 * 640];
        let (mut sum, mut sq, mut n) = (0f64, 0f64, 0f64);
        for y in 0..480 {
            row_noise(7, y, 2.0, &mut row);
            for &v in &row {
                sum += f64::from(v);
                sq += f64::from(v) * f64::from(v);
                n += 1.0;
            }
        }
        let mean = sum / n;
        let sigma = (sq / n - mean * mean).sqrt();
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((sigma - 2.0).abs() < 0.01, "σ {sigma}");
    }

    #[test]
    fn rows_and_seeds_draw_different_noise_and_the_same_row_the_same() {
        let draw = |seed, y| {
            let mut r = vec![0f32; 96];
            row_noise(seed, y, 2.0, &mut r);
            r
        };
        assert_eq!(draw(3, 10), draw(3, 10));
        assert_ne!(draw(3, 10), draw(3, 11));
        assert_ne!(draw(3, 10), draw(4, 10));
        // Neighbouring rows are not correlated.
        let (a, b) = (draw(5, 0), draw(5, 1));
        let c: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum::<f32>() / (4.0 * 96.0);
        assert!(c.abs() < 0.35, "correlation {c}");
    }

    #[test]
    fn no_noise_without_a_positive_sigma() {
        let mut r = vec![1f32; 12];
        row_noise(1, 0, 0.0, &mut r);
        assert!(r.iter().all(|&v| v == 0.0));
        row_noise(1, 0, f32::NAN, &mut r);
        assert!(r.iter().all(|&v| v == 0.0));
    }
}
