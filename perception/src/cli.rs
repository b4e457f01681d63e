//! Command-line entry points the `cell` binary wires in:
//! `cell mark make OBJECT.toml -o DIR` and `cell mark read IMAGE --camera CAMERA.toml [--json]`.

use crate::camera::Camera;
use crate::description::{Kind, ObjectDescription, Surface};
use crate::geometry::{rotation_rows, rpy_deg, translation_mm};
use crate::mark::{MarkDesign, PRINT_HALF, render_sheet_svg};
use crate::payload::MarkPayload;
use crate::reader::{FrameResult, MarkReader, ReaderConfig};
use anyhow::{Context, bail};
use image::{Rgb, RgbImage};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `cell mark make OBJECT.toml -o DIR`: print-ready marks for an object.
#[derive(Debug, Clone, clap::Args)]
pub struct MarkMakeArgs {
    /// Object (or table) description TOML.
    pub object: PathBuf,
    /// Output directory (created if missing).
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
    /// Raster resolution of the PNGs, dots per inch (72..=1200).
    #[arg(long, default_value_t = 300.0)]
    pub dpi: f64,
}

/// `cell mark read IMAGE --camera CAMERA.toml [--json]`: poses and payloads of the marks in an image.
#[derive(Debug, Clone, clap::Args)]
pub struct MarkReadArgs {
    /// PNG or JPEG image.
    pub image: PathBuf,
    /// Camera TOML (fx_px, fy_px, cx_px, cy_px, width_px, height_px, [distortion]).
    #[arg(long)]
    pub camera: PathBuf,
    /// Print one JSON object {"marks":[...],"rejected":[...]}.
    #[arg(long)]
    pub json: bool,
}

/// Run `cell mark make`.
pub fn run_mark_make(args: MarkMakeArgs) -> anyhow::Result<()> {
    if !(72.0..=1200.0).contains(&args.dpi) {
        bail!("--dpi {} must be 72..=1200", args.dpi);
    }
    let desc = ObjectDescription::load(&args.object)?;
    let made = make_marks(&desc, &args.out, args.dpi)?;
    for m in &made {
        println!("{m}");
    }
    Ok(())
}

/// Write every mark of a description as PNG (at `dpi`) and SVG (true size), plus an A4
/// sheet (SVG and PNG); returns one human-readable line per file group.
pub fn make_marks(desc: &ObjectDescription, out: &Path, dpi: f64) -> anyhow::Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut lines = Vec::new();
    let mut sheet = Vec::new();
    for i in 0..desc.marks.len() {
        let payload = MarkPayload::from_description(desc, i)?;
        let design = MarkDesign::new(&payload)?;
        let px = 2.0 * PRINT_HALF * design.size_m / 0.0254 * dpi;
        if px > 8192.0 {
            bail!(
                "mark {i} of {}: {:.0} px at {dpi} dpi exceeds the 8192 px raster limit; lower --dpi",
                desc.name,
                px
            );
        }
        let stem = format!("{}_mark{}", desc.name, i);
        let (png, side_m) = design.render_png(dpi);
        let png_path = out.join(format!("{stem}.png"));
        std::fs::write(&png_path, crate::mark::png_with_dpi(&png, dpi)?)
            .with_context(|| format!("cannot write {}", png_path.display()))?;
        let svg_path = out.join(format!("{stem}.svg"));
        std::fs::write(&svg_path, design.render_svg())
            .with_context(|| format!("cannot write {}", svg_path.display()))?;
        lines.push(format!(
            "{stem}: mark {:.1} mm (print {:.1} mm incl. white margin; PNG {} px at {dpi} dpi = {:.2} mm), payload {} bytes, QR version {} ({} modules of {:.2} mm){}",
            design.size_m * 1e3,
            2.0 * PRINT_HALF * design.size_m * 1e3,
            png.width(),
            side_m * 1e3,
            design.payload_len,
            design.qr_version,
            design.modules,
            design.module_m() * 1e3,
            match payload.surface {
                Surface::Plane => String::new(),
                Surface::Cylinder { radius_m } => format!(", wrap round r = {:.1} mm with the mark's y axis along the cylinder", radius_m * 1e3),
            }
        ));
        sheet.push((stem, design));
    }
    let sheet_svg = out.join(format!("{}_sheet.svg", desc.name));
    std::fs::write(&sheet_svg, render_sheet_svg(&sheet))?;
    let sheet_png = out.join(format!("{}_sheet.png", desc.name));
    std::fs::write(
        &sheet_png,
        crate::mark::png_with_dpi(&render_sheet_png(&sheet, dpi), dpi)?,
    )?;
    lines.push(format!(
        "{}: A4 sheet with {} marks ({} and {})",
        desc.name,
        sheet.len(),
        sheet_svg.display(),
        sheet_png.display()
    ));
    Ok(lines)
}

/// The A4 sheet as a raster at `dpi` (same layout as the SVG sheet, without captions).
pub fn render_sheet_png(marks: &[(String, MarkDesign)], dpi: f64) -> RgbImage {
    let px_per_mm = dpi / 25.4;
    let (w, h) = ((210.0 * px_per_mm) as u32, (297.0 * px_per_mm) as u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let (mut x, mut y, mut row_h) = (10.0, 10.0, 0.0f64);
    for (_, m) in marks {
        let total = 2.0 * PRINT_HALF * m.size_m * 1e3;
        if x + total > 200.0 {
            x = 10.0;
            y += row_h + 8.0;
            row_h = 0.0;
        }
        let (png, _) = m.render_png(dpi);
        let (ox, oy) = ((x * px_per_mm) as i64, (y * px_per_mm) as i64);
        image::imageops::overlay(&mut img, &png, ox, oy);
        x += total + 8.0;
        row_h = row_h.max(total);
    }
    img
}

/// Largest image `cell mark read` accepts (either side), pixels.
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// Load a PNG or JPEG as RGB, with decoder limits and clear errors.
pub fn load_image(path: &Path) -> anyhow::Result<RgbImage> {
    let mut reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    match reader.format() {
        Some(image::ImageFormat::Png) | Some(image::ImageFormat::Jpeg) => {}
        other => bail!(
            "image {}: format {:?} is not PNG or JPEG",
            path.display(),
            other
        ),
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(1 << 30);
    reader.limits(limits);
    let img = reader.decode().with_context(|| {
        format!(
            "image {}: cannot decode (truncated or corrupt?)",
            path.display()
        )
    })?;
    Ok(img.to_rgb8())
}

/// One accepted mark, as `cell mark read --json` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct MarkJson {
    pub object: String,
    pub kind: String,
    pub container: String,
    pub mark_index: u8,
    pub mark_count: u8,
    pub size_mm: f64,
    pub surface: String,
    pub radius_mm: Option<f64>,
    /// camera_from_mark translation.
    pub translation_mm: [f64; 3],
    /// camera_from_mark rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Roll-pitch-yaw of the rotation: R = Rz(yaw) Ry(pitch) Rx(roll).
    pub rpy_deg: [f64; 3],
    /// Outer band corners: top-left (with the orientation hole), top-right, bottom-right, bottom-left.
    pub corners_px: [[f64; 2]; 4],
    pub reprojection_rms_px: f64,
    pub edge_inlier_fraction: f64,
    /// 1-σ of the translation (camera frame), from the edge fit's covariance.
    pub sigma_translation_mm: [f64; 3],
    /// 1-σ of the rotation (small angles about the camera axes), from the same.
    pub sigma_rotation_deg: [f64; 3],
    pub qr_version: u8,
    pub px_per_module: f64,
    pub solution_choice: String,
    pub alternative_translation_mm: Option<[f64; 3]>,
    pub alternative_rpy_deg: Option<[f64; 3]>,
}

/// One rejected mark.
#[derive(Debug, Clone, Serialize)]
pub struct RejectedJson {
    pub centre_px: [f64; 2],
    pub corners_px: [[f64; 2]; 4],
    pub reason: String,
}

/// The whole `--json` output.
#[derive(Debug, Clone, Serialize)]
pub struct ReadJson {
    pub marks: Vec<MarkJson>,
    pub rejected: Vec<RejectedJson>,
}

impl From<&FrameResult> for ReadJson {
    fn from(r: &FrameResult) -> Self {
        ReadJson {
            marks: r
                .marks
                .iter()
                .map(|m| MarkJson {
                    object: m.payload.name.clone(),
                    kind: match m.payload.kind {
                        Kind::Object => "object".into(),
                        Kind::Table => "table".into(),
                    },
                    container: m.payload.container.clone(),
                    mark_index: m.payload.mark_index,
                    mark_count: m.payload.mark_count,
                    size_mm: m.payload.size_m * 1e3,
                    surface: match m.payload.surface {
                        Surface::Plane => "plane".into(),
                        Surface::Cylinder { .. } => "cylinder".into(),
                    },
                    radius_mm: match m.payload.surface {
                        Surface::Plane => None,
                        Surface::Cylinder { radius_m } => Some(radius_m * 1e3),
                    },
                    translation_mm: translation_mm(&m.camera_from_mark),
                    rotation: rotation_rows(&m.camera_from_mark),
                    rpy_deg: rpy_deg(&m.camera_from_mark),
                    corners_px: m.corners_px,
                    reprojection_rms_px: m.reprojection_rms_px,
                    edge_inlier_fraction: m.edge_inlier_fraction,
                    sigma_translation_mm: [3, 4, 5]
                        .map(|i| m.covariance[(i, i)].max(0.0).sqrt() * 1e3),
                    sigma_rotation_deg: [0, 1, 2]
                        .map(|i| m.covariance[(i, i)].max(0.0).sqrt().to_degrees()),
                    qr_version: m.qr_version,
                    px_per_module: m.px_per_module,
                    solution_choice: m.choice.reason.clone(),
                    alternative_translation_mm: m.choice.alternative.as_ref().map(translation_mm),
                    alternative_rpy_deg: m.choice.alternative.as_ref().map(rpy_deg),
                })
                .collect(),
            rejected: r
                .rejected
                .iter()
                .map(|j| RejectedJson {
                    centre_px: j.centre_px,
                    corners_px: j.corners_px,
                    reason: j.reason.to_string(),
                })
                .collect(),
        }
    }
}

/// Read an image file with a camera file.
pub fn read_image_file(image: &Path, camera: &Path) -> anyhow::Result<FrameResult> {
    let cam = Camera::load(camera)?;
    let img = load_image(image)?;
    if img.width() != cam.width_px || img.height() != cam.height_px {
        bail!(
            "image {} is {}x{} px but camera file {} describes {}x{} px",
            image.display(),
            img.width(),
            img.height(),
            camera.display(),
            cam.width_px,
            cam.height_px
        );
    }
    Ok(MarkReader::new(cam, ReaderConfig::default()).read(&img))
}

/// Run `cell mark read`.
pub fn run_mark_read(args: MarkReadArgs) -> anyhow::Result<()> {
    let res = read_image_file(&args.image, &args.camera)?;
    let out = ReadJson::from(&res);
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
        return Ok(());
    }
    if out.marks.is_empty() && out.rejected.is_empty() {
        println!("no marks seen");
    }
    for m in &out.marks {
        println!(
            "{} mark {}/{} ({}, {:.1} mm{}): t = [{:.2}, {:.2}, {:.2}] mm, rpy = [{:.2}, {:.2}, {:.2}] deg, reprojection {:.3} px, QR v{} at {:.1} px/module",
            m.object,
            m.mark_index,
            m.mark_count,
            m.surface,
            m.size_mm,
            m.radius_mm
                .map(|r| format!(", r {r:.1} mm"))
                .unwrap_or_default(),
            m.translation_mm[0],
            m.translation_mm[1],
            m.translation_mm[2],
            m.rpy_deg[0],
            m.rpy_deg[1],
            m.rpy_deg[2],
            m.reprojection_rms_px,
            m.qr_version,
            m.px_per_module
        );
        println!(
            "    R = {:?}",
            m.rotation.map(|r| r.map(|v| (v * 1e4).round() / 1e4))
        );
        println!(
            "    corners px (TL, TR, BR, BL) = {:?}",
            m.corners_px.map(|c| c.map(|v| (v * 100.0).round() / 100.0))
        );
        println!(
            "    container {}; choice: {}",
            if m.container.is_empty() {
                "-"
            } else {
                &m.container
            },
            m.solution_choice
        );
    }
    for r in &out.rejected {
        println!(
            "rejected mark at ({:.0}, {:.0}) px: {}",
            r.centre_px[0], r.centre_px[1], r.reason
        );
    }
    Ok(())
}
