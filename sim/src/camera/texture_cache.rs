//! Mark rasters kept on disk between runs: every trial of `cell demo` starts a new
//! `cell-sim`, and drawing a scene's marks at 300 dpi (4 × 4 samples a texel) took about
//! half of its start — the same rasters each time. A file is used only when its key (the
//! design, the dpi and the drawing's version) matches byte for byte and its size is
//! exactly what its header says; anything else is drawn again and the file replaced.
//! A cache that cannot be written costs only the drawing.

use super::MarkTexture;
use image::RgbImage;
use perception::mark::MarkDesign;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Raised whenever `MarkDesign::render_png` draws differently.
const DRAWING_VERSION: u32 = 1;
const MAGIC: &[u8; 8] = b"MCTEX\0\0\x01";
/// The largest raster `render_png` draws (texels a side).
const MAX_SIDE: u32 = 8192;

/// The folder of the cache: `$MARKCELL_TEXTURE_CACHE`, else `markcell-textures` in the
/// temp dir; `MARKCELL_TEXTURE_CACHE=off` turns it off.
pub fn cache_dir() -> Option<PathBuf> {
    match std::env::var_os("MARKCELL_TEXTURE_CACHE") {
        Some(v) if v == "off" => None,
        Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
        _ => Some(std::env::temp_dir().join("markcell-textures")),
    }
}

/// The texture of `design` at `dpi`, from `dir` when there, else drawn (and stored).
pub fn texture(design: &MarkDesign, dpi: f64, dir: Option<&Path>) -> MarkTexture {
    let key = key(design, dpi);
    let path = dir.map(|d| d.join(format!("{:016x}.tex", fnv1a(&key))));
    if let Some(p) = &path
        && let Some(t) = load(p, &key, design)
    {
        return t;
    }
    let t = MarkTexture::from_design(design, dpi);
    if let Some(p) = &path
        && let Err(e) = store(p, &key, &t)
    {
        tracing::debug!("texture cache {}: {e}", p.display());
    }
    t
}

/// Everything the drawing depends on.
fn key(design: &MarkDesign, dpi: f64) -> Vec<u8> {
    let mut k = Vec::with_capacity(32 + design.dark.len() / 8);
    k.extend_from_slice(&DRAWING_VERSION.to_le_bytes());
    k.extend_from_slice(&dpi.to_bits().to_le_bytes());
    k.extend_from_slice(&design.size_m.to_bits().to_le_bytes());
    k.push(design.qr_version);
    k.extend_from_slice(&(design.modules as u64).to_le_bytes());
    k.extend_from_slice(&(design.dark.len() as u64).to_le_bytes());
    for bits in design.dark.chunks(8) {
        k.push(
            bits.iter()
                .enumerate()
                .fold(0u8, |b, (i, &d)| b | (u8::from(d) << i)),
        );
    }
    k
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The file: magic, key length and key, side (texels), printed side (m), RGB texels.
fn load(path: &Path, key: &[u8], design: &MarkDesign) -> Option<MarkTexture> {
    let bytes = std::fs::read(path).ok()?;
    let rest = bytes.strip_prefix(MAGIC.as_slice())?;
    let (len, rest) = rest.split_first_chunk::<4>()?;
    let len = u32::from_le_bytes(*len) as usize;
    let (stored_key, rest) = rest.split_at_checked(len)?;
    if stored_key != key {
        return None;
    }
    let (side, rest) = rest.split_first_chunk::<4>()?;
    let side = u32::from_le_bytes(*side);
    let (printed, texels) = rest.split_first_chunk::<8>()?;
    let printed_side_m = f64::from_le_bytes(*printed);
    let plausible = (16..=MAX_SIDE).contains(&side)
        && printed_side_m.is_finite()
        && printed_side_m > 0.0
        && texels.len() == 3 * side as usize * side as usize;
    if !plausible {
        return None;
    }
    let image = RgbImage::from_raw(side, side, texels.to_vec())?;
    Some(MarkTexture {
        image,
        printed_side_m,
        size_m: design.size_m,
        modules: design.modules,
    })
}

/// Written to a file of its own, then renamed over the entry: a reader never sees half.
fn store(path: &Path, key: &[u8], t: &MarkTexture) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(MAGIC)?;
    f.write_all(&(key.len() as u32).to_le_bytes())?;
    f.write_all(key)?;
    f.write_all(&t.image.width().to_le_bytes())?;
    f.write_all(&t.printed_side_m.to_le_bytes())?;
    f.write_all(t.image.as_raw())?;
    f.sync_data()?;
    drop(f);
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::description::ObjectDescription;
    use perception::payload::MarkPayload;

    fn design(toml: &str, mark: usize) -> MarkDesign {
        let d = ObjectDescription::from_toml_str(toml).expect("description");
        MarkDesign::new(&MarkPayload::from_description(&d, mark).expect("payload")).expect("design")
    }

    #[test]
    fn a_cached_texture_is_the_drawn_one_and_a_damaged_file_is_drawn_again() {
        let dir = std::env::temp_dir().join(format!("markcell-tex-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let d = design(perception::objects::BOTTLE_500ML, 0);
        let drawn = MarkTexture::from_design(&d, 100.0);
        let first = texture(&d, 100.0, Some(&dir));
        assert_eq!(first.image, drawn.image);
        let files: Vec<_> = std::fs::read_dir(&dir).expect("dir").flatten().collect();
        assert_eq!(files.len(), 1, "one entry, no temporary left");
        let path = files[0].path();
        let again = load(&path, &key(&d, 100.0), &d).expect("loads");
        assert_eq!(again.image, drawn.image);
        assert_eq!(again.printed_side_m, drawn.printed_side_m);
        // Another design or dpi does not match the entry.
        assert!(
            load(
                &path,
                &key(&design(perception::objects::BOTTLE_500ML, 1), 100.0),
                &d
            )
            .is_none()
        );
        assert!(load(&path, &key(&d, 101.0), &d).is_none());
        // Cut short, or with a side that does not fit the bytes: drawn again, replaced.
        let bytes = std::fs::read(&path).expect("read");
        std::fs::write(&path, &bytes[..bytes.len() - 1]).expect("write");
        assert!(load(&path, &key(&d, 100.0), &d).is_none());
        assert_eq!(texture(&d, 100.0, Some(&dir)).image, drawn.image);
        assert!(load(&path, &key(&d, 100.0), &d).is_some(), "replaced");
        std::fs::write(&path, b"MCTEX").expect("write");
        assert_eq!(texture(&d, 100.0, Some(&dir)).image, drawn.image);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn without_a_writable_cache_the_texture_is_drawn() {
        let d = design(perception::objects::BOTTLE_500ML, 0);
        let nowhere = Path::new("/proc/markcell-no-such-cache");
        let t = texture(&d, 100.0, Some(nowhere));
        assert_eq!(t.image, MarkTexture::from_design(&d, 100.0).image);
        assert_eq!(texture(&d, 100.0, None).image, t.image);
    }
}
