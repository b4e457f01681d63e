//! The printed mark: layout, surface model, and the generator (PNG, SVG, sheet).
//!
//! Layout, in units of the mark side S (the outer edge of the coloured square), in the
//! mark frame (origin at the centre of the square, x to the right and y up as the printed
//! image is seen upright, z out of the printed face towards the viewer):
//!
//! - a magenta square band, outer edge ±0.5 S, inner edge ±0.39 S;
//! - an orientation hole: a white square of side 0.06 S centred at (−0.445 S, +0.445 S),
//!   in the band's top-left corner — it breaks the square's 4-fold symmetry, so the outer
//!   part alone gives the rotation about the normal;
//! - the QR code (no quiet zone of its own) filling ±0.35 S; white between it and the band;
//! - a white margin of 0.05 S outside the band (part of the print, cut along it).
//!
//! On a cylinder the mark is wrapped with its y axis parallel to the cylinder axis; the
//! mark frame then sits at the mark centre on the surface, z along the outward surface normal.

use crate::payload::MarkPayload;
use image::RgbImage;
use nalgebra::Vector3;
use qrcode::{EcLevel, QrCode};
use std::fmt::Write as _;

/// Outer edge of the band (half side), units of S.
pub const OUTER: f64 = 0.5;
/// Inner edge of the band (half side).
pub const INNER: f64 = 0.39;
/// Centre of the orientation hole: (−HOLE_CENTRE, +HOLE_CENTRE).
pub const HOLE_CENTRE: f64 = 0.445;
/// Half side of the orientation hole.
pub const HOLE_HALF: f64 = 0.03;
/// Half side of the QR code area.
pub const QR_HALF: f64 = 0.35;
/// White margin printed outside the band.
pub const MARGIN: f64 = 0.05;
/// Half side of the whole print.
pub const PRINT_HALF: f64 = OUTER + MARGIN;
/// The band colour (sRGB), a printable magenta: cheap to find (high red and blue, low green
/// is rare on tables and packaging), dark in the green channel for sharp edges.
pub const MAGENTA: [u8; 3] = [225, 20, 140];
/// QR error-correction level used for marks.
pub const EC_LEVEL: EcLevel = EcLevel::L;

/// Number of modules of a QR version.
pub fn modules_of_version(version: u8) -> usize {
    17 + 4 * version as usize
}

/// A mark ready to draw: its QR modules and physical size.
#[derive(Debug, Clone)]
pub struct MarkDesign {
    pub size_m: f64,
    /// QR version (1..=40).
    pub qr_version: u8,
    /// Modules per side.
    pub modules: usize,
    /// Row-major, `true` = dark.
    pub dark: Vec<bool>,
    /// The payload bytes in the code.
    pub payload_len: usize,
}

/// Why a mark could not be made.
#[derive(Debug, thiserror::Error)]
pub enum MarkError {
    #[error(transparent)]
    Payload(#[from] crate::payload::PayloadError),
    #[error("QR encoding failed: {0:?}")]
    Qr(qrcode::types::QrError),
    #[error("image: {0}")]
    Image(#[from] image::ImageError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

impl MarkDesign {
    /// Design the mark for a payload.
    pub fn new(payload: &MarkPayload) -> Result<Self, MarkError> {
        let bytes = payload.encode()?;
        Self::from_bytes(&bytes, payload.size_m)
    }

    /// Design a mark carrying raw bytes (tests use this for hostile payloads).
    pub fn from_bytes(bytes: &[u8], size_m: f64) -> Result<Self, MarkError> {
        let code = QrCode::with_error_correction_level(bytes, EC_LEVEL).map_err(MarkError::Qr)?;
        let modules = code.width();
        let qr_version = match code.version() {
            qrcode::Version::Normal(v) => v as u8,
            qrcode::Version::Micro(v) => v as u8,
        };
        let dark = code
            .to_colors()
            .into_iter()
            .map(|c| c == qrcode::Color::Dark)
            .collect();
        Ok(MarkDesign {
            size_m,
            qr_version,
            modules,
            dark,
            payload_len: bytes.len(),
        })
    }

    /// Side of one QR module, metres.
    pub fn module_m(&self) -> f64 {
        2.0 * QR_HALF * self.size_m / self.modules as f64
    }

    /// Colour at mark coordinates (u, v) in units of S.
    pub fn colour_at(&self, u: f64, v: f64) -> [u8; 3] {
        const WHITE: [u8; 3] = [255, 255, 255];
        let a = u.abs().max(v.abs());
        if a > OUTER {
            return WHITE;
        }
        if a > INNER {
            if (u + HOLE_CENTRE).abs() < HOLE_HALF && (v - HOLE_CENTRE).abs() < HOLE_HALF {
                return WHITE;
            }
            return MAGENTA;
        }
        if u.abs() < QR_HALF && v.abs() < QR_HALF {
            let n = self.modules as f64;
            // The saturating cast is floor() for these (>= 0; below 0 both give 0).
            let col = ((u + QR_HALF) / (2.0 * QR_HALF) * n) as usize;
            let row = ((QR_HALF - v) / (2.0 * QR_HALF) * n) as usize;
            let (col, row) = (col.min(self.modules - 1), row.min(self.modules - 1));
            if self.dark[row * self.modules + col] {
                return [0, 0, 0];
            }
        }
        WHITE
    }

    /// Raster the whole print (band, code and margin) at `dpi`, anti-aliased (4x4 samples).
    /// Returns the image and its exact printed side in metres. Rows are shared out over two
    /// threads; every sample position is computed as before, so the raster is the same.
    pub fn render_png(&self, dpi: f64) -> (RgbImage, f64) {
        let px_per_m = dpi / 0.0254;
        let side_m = 2.0 * PRINT_HALF * self.size_m;
        let n = ((side_m * px_per_m).round() as u32).clamp(16, 8192);
        let side_exact_m = n as f64 / px_per_m;
        const SS: u32 = 4;
        // Scale so the print half-side maps to PRINT_HALF exactly for the exact size.
        let half = PRINT_HALF * side_exact_m / side_m;
        // The sample coordinates of every column (u) and row (v), as the 4x4 grid has them.
        let coord = |i: u32, s: u32| (i as f64 + (s as f64 + 0.5) / SS as f64) / n as f64;
        let us: Vec<f64> = (0..n)
            .flat_map(|col| (0..SS).map(move |sx| (col, sx)))
            .map(|(col, sx)| (coord(col, sx) * 2.0 - 1.0) * half)
            .collect();
        let row_px = 3 * n as usize;
        let mut raw = vec![0u8; row_px * n as usize];
        let draw_row = |row: u32, out: &mut [u8]| {
            let vs: [f64; SS as usize] =
                std::array::from_fn(|sy| (1.0 - coord(row, sy as u32) * 2.0) * half);
            for (col, px) in out.chunks_exact_mut(3).enumerate() {
                let mut acc = [0u32; 3];
                for &v in &vs {
                    for &u in &us[col * SS as usize..(col + 1) * SS as usize] {
                        let c = self.colour_at(u, v);
                        for k in 0..3 {
                            acc[k] += c[k] as u32;
                        }
                    }
                }
                let d = SS * SS;
                for k in 0..3 {
                    px[k] = (acc[k] / d) as u8;
                }
            }
        };
        const THREADS: usize = 2;
        std::thread::scope(|scope| {
            let mut shares: Vec<Vec<(u32, &mut [u8])>> = (0..THREADS).map(|_| Vec::new()).collect();
            for (row, out) in raw.chunks_mut(row_px).enumerate() {
                shares[row % THREADS].push((row as u32, out));
            }
            let draw = |rows: Vec<(u32, &mut [u8])>| {
                for (row, out) in rows {
                    draw_row(row, out);
                }
            };
            let mut shares = shares.into_iter();
            let mine = shares.next().unwrap_or_default();
            for rows in shares {
                scope.spawn(move || draw(rows));
            }
            draw(mine);
        });
        let img = RgbImage::from_raw(n, n, raw).expect("print raster size");
        (img, side_exact_m)
    }

    /// SVG elements of the print, with its top-left corner at (x0, y0) mm.
    fn svg_body(&self, x0: f64, y0: f64) -> String {
        let s = self.size_m * 1e3;
        let mut out = String::new();
        let p = |v: f64| v * s; // units of S -> mm
        let total = 2.0 * PRINT_HALF * s;
        let _ = writeln!(
            out,
            r##"<rect x="{x0:.4}" y="{y0:.4}" width="{total:.4}" height="{total:.4}" fill="#ffffff"/>"##
        );
        let cx = x0 + total / 2.0;
        let cy = y0 + total / 2.0;
        // Band with the orientation hole (even-odd fill). SVG y grows downwards: mark +y is up.
        let sq = |half: f64, ux: f64, vy: f64| {
            let (l, t) = (cx + p(ux - half), cy - p(vy + half));
            let w = p(2.0 * half);
            format!("M{l:.4},{t:.4}h{w:.4}v{w:.4}h{:.4}z", -w)
        };
        let _ = writeln!(
            out,
            r#"<path fill-rule="evenodd" fill="rgb({},{},{})" d="{} {} {}"/>"#,
            MAGENTA[0],
            MAGENTA[1],
            MAGENTA[2],
            sq(OUTER, 0.0, 0.0),
            sq(INNER, 0.0, 0.0),
            sq(HOLE_HALF, -HOLE_CENTRE, HOLE_CENTRE)
        );
        let m = self.module_m() * 1e3;
        let qx = cx - p(QR_HALF);
        let qy = cy - p(QR_HALF);
        let mut d = String::new();
        for row in 0..self.modules {
            for col in 0..self.modules {
                if self.dark[row * self.modules + col] {
                    let _ = write!(
                        d,
                        "M{:.4},{:.4}h{m:.4}v{m:.4}h{:.4}z",
                        qx + col as f64 * m,
                        qy + row as f64 * m,
                        -m
                    );
                }
            }
        }
        let _ = writeln!(out, r##"<path fill="#000000" d="{d}"/>"##);
        out
    }

    /// A stand-alone SVG of the print at true physical size (millimetres).
    pub fn render_svg(&self) -> String {
        let total = 2.0 * PRINT_HALF * self.size_m * 1e3;
        format!(
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{total:.3}mm\" height=\"{total:.3}mm\" viewBox=\"0 0 {total:.4} {total:.4}\">\n{}</svg>\n",
            self.svg_body(0.0, 0.0)
        )
    }
}

/// Encode an RGB image as PNG with a pHYs chunk, so print tools use the stated DPI.
pub fn png_with_dpi(img: &RgbImage, dpi: f64) -> Result<Vec<u8>, MarkError> {
    let mut raw = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut raw), image::ImageFormat::Png)?;
    // Signature (8) + IHDR chunk (4 + 4 + 13 + 4): insert pHYs right after IHDR.
    let at = 8 + 25;
    if raw.len() < at || &raw[12..16] != b"IHDR" {
        return Ok(raw);
    }
    let ppm = (dpi / 0.0254).round() as u32;
    let mut chunk = Vec::with_capacity(21);
    chunk.extend_from_slice(&9u32.to_be_bytes());
    chunk.extend_from_slice(b"pHYs");
    chunk.extend_from_slice(&ppm.to_be_bytes());
    chunk.extend_from_slice(&ppm.to_be_bytes());
    chunk.push(1); // unit: metre
    let crc = crc32(&chunk[4..]);
    chunk.extend_from_slice(&crc.to_be_bytes());
    let mut out = raw[..at].to_vec();
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&raw[at..]);
    Ok(out)
}

/// CRC-32 (IEEE; the catalogue's CRC-32/ISO-HDLC), as PNG chunks use.
fn crc32(data: &[u8]) -> u32 {
    const IEEE: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    IEEE.checksum(data)
}

/// An A4 sheet (SVG, millimetres) with all the given marks and a caption under each.
pub fn render_sheet_svg(marks: &[(String, MarkDesign)]) -> String {
    let (w, h) = (210.0, 297.0);
    let mut body = String::new();
    let (mut x, mut y, mut row_h) = (10.0, 10.0, 0.0f64);
    for (caption, m) in marks {
        let total = 2.0 * PRINT_HALF * m.size_m * 1e3;
        if x + total > w - 10.0 {
            x = 10.0;
            y += row_h + 8.0;
            row_h = 0.0;
        }
        body.push_str(&m.svg_body(x, y));
        let _ = writeln!(
            body,
            r#"<text x="{:.2}" y="{:.2}" font-family="sans-serif" font-size="3">{} ({:.1} mm)</text>"#,
            x,
            y + total + 4.0,
            xml_escape(caption),
            m.size_m * 1e3
        );
        x += total + 8.0;
        row_h = row_h.max(total);
    }
    format!(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}mm\" height=\"{h}mm\" viewBox=\"0 0 {w} {h}\">\n<rect width=\"{w}\" height=\"{h}\" fill=\"#ffffff\"/>\n{body}</svg>\n"
    )
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A point of the mark surface, in units of S, for mark coordinates (u, v) and curvature
/// `kappa` = S / radius (0 = flat). The cylinder's axis is parallel to y through
/// (0, 0, −1/kappa): the surface curves away from the viewer.
#[inline]
pub fn surface_point(u: f64, v: f64, kappa: f64) -> Vector3<f64> {
    if kappa.abs() < 1e-6 {
        // Second-order expansion keeps the curvature derivative smooth near 0.
        Vector3::new(u - kappa * kappa * u * u * u / 6.0, v, -kappa * u * u / 2.0)
    } else {
        let a = kappa * u;
        Vector3::new(a.sin() / kappa, v, -(1.0 - a.cos()) / kappa)
    }
}

/// An edge of the band, for model-based refinement: a point on it and the in-surface
/// normal pointing from magenta (dark in green) to white.
#[derive(Debug, Clone, Copy)]
pub struct EdgeSample {
    pub u: f64,
    pub v: f64,
    pub nu: f64,
    pub nv: f64,
}

/// Edge samples along the band's outer and inner edges, `per_side` on each of the 8 sides,
/// skipping the corners and the orientation hole.
pub fn edge_samples(per_side: usize) -> Vec<EdgeSample> {
    let mut out = Vec::with_capacity(per_side * 8);
    for (half, outward) in [(OUTER, 1.0), (INNER, -1.0)] {
        let lo = -half * 0.82;
        let hi = half * 0.82;
        for i in 0..per_side {
            let t = lo + (hi - lo) * (i as f64 + 0.5) / per_side as f64;
            // right, left, top, bottom sides
            out.push(EdgeSample {
                u: half,
                v: t,
                nu: outward,
                nv: 0.0,
            });
            out.push(EdgeSample {
                u: -half,
                v: t,
                nu: -outward,
                nv: 0.0,
            });
            out.push(EdgeSample {
                u: t,
                v: half,
                nu: 0.0,
                nv: outward,
            });
            out.push(EdgeSample {
                u: t,
                v: -half,
                nu: 0.0,
                nv: -outward,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksums_match_the_catalogue_check_values() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crate::payload::crc16(b"123456789"), 0x29B1);
    }

    /// The raster as it was drawn before it was split over threads: one sample at a time.
    fn render_png_reference(d: &MarkDesign, dpi: f64) -> (RgbImage, f64) {
        let px_per_m = dpi / 0.0254;
        let side_m = 2.0 * PRINT_HALF * d.size_m;
        let n = ((side_m * px_per_m).round() as u32).clamp(16, 8192);
        let side_exact_m = n as f64 / px_per_m;
        let mut img = RgbImage::new(n, n);
        let ss = 4;
        for row in 0..n {
            for col in 0..n {
                let mut acc = [0u32; 3];
                for sy in 0..ss {
                    for sx in 0..ss {
                        let fx = (col as f64 + (sx as f64 + 0.5) / ss as f64) / n as f64;
                        let fy = (row as f64 + (sy as f64 + 0.5) / ss as f64) / n as f64;
                        let half = PRINT_HALF * side_exact_m / side_m;
                        let u = (fx * 2.0 - 1.0) * half;
                        let v = (1.0 - fy * 2.0) * half;
                        let c = d.colour_at(u, v);
                        for k in 0..3 {
                            acc[k] += c[k] as u32;
                        }
                    }
                }
                let dd = (ss * ss) as u32;
                img.put_pixel(
                    col,
                    row,
                    image::Rgb([
                        (acc[0] / dd) as u8,
                        (acc[1] / dd) as u8,
                        (acc[2] / dd) as u8,
                    ]),
                );
            }
        }
        (img, side_exact_m)
    }

    #[test]
    fn the_raster_is_the_one_drawn_sample_by_sample() {
        for (text, index, dpi) in [
            (crate::objects::JUICE_250ML, 0, 300.0),
            (crate::objects::BOTTLE_500ML, 0, 150.0),
            (crate::objects::FLASHLIGHT, 0, 97.0),
        ] {
            let desc = crate::ObjectDescription::from_toml_str(text).expect("description");
            let payload = MarkPayload::from_description(&desc, index).expect("payload");
            let design = MarkDesign::new(&payload).expect("design");
            let (a, sa) = design.render_png(dpi);
            let (b, sb) = render_png_reference(&design, dpi);
            assert_eq!(sa, sb);
            assert_eq!(a.dimensions(), b.dimensions());
            assert!(a.as_raw() == b.as_raw(), "the rasters differ at {dpi} dpi");
        }
    }
}
