//! Pixels as a device delivers them, turned into the two layouts a frame on the bus may have
//! ([`PixelFormat::Rgb8`], [`PixelFormat::Gray8`]), tightly packed (stride = width × bytes
//! per pixel).
//!
//! The input is untrusted: sizes are bounded, the buffer length is checked against width ×
//! height × bytes per pixel (and the stride), and nothing here panics on any input.

use shm_schema::PixelFormat;

pub use crate::mjpeg::decode_mjpeg;

/// Largest frame side accepted, px (the camera file's own bound).
pub const MAX_SIDE_PX: u32 = 16384;
/// Largest frame accepted, pixels (a 64 Mpx sensor).
pub const MAX_PIXELS: u64 = 64 << 20;

/// Why a buffer was not turned into a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error(
        "frame size {width}x{height} px is outside 1..={MAX_SIDE_PX} per side or {MAX_PIXELS} px"
    )]
    Size { width: u32, height: u32 },
    #[error("YUYV needs an even width, got {0} px")]
    OddWidth(u32),
    #[error("stride {stride} bytes is less than {width} px x {bpp} bytes")]
    Stride { stride: u32, width: u32, bpp: u32 },
    #[error("buffer holds {got} bytes, {width}x{height} px with a stride of {stride} needs {want}")]
    Short {
        got: usize,
        want: usize,
        width: u32,
        height: u32,
        stride: u32,
    },
    #[error("JPEG: {0}")]
    Jpeg(String),
    #[error("JPEG is {got_w}x{got_h} px, the frame should be {want_w}x{want_h} px")]
    JpegSize {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
}

/// Checks a frame size against the bounds.
pub fn check_size(width: u32, height: u32) -> Result<(), ConvertError> {
    let pixels = u64::from(width) * u64::from(height);
    if width == 0
        || height == 0
        || width > MAX_SIDE_PX
        || height > MAX_SIDE_PX
        || pixels > MAX_PIXELS
    {
        return Err(ConvertError::Size { width, height });
    }
    Ok(())
}

/// Checks that `len` bytes hold `height` rows of `width` px at `bpp` bytes, `stride` apart
/// (the last row need not be padded).
fn check_buffer(
    len: usize,
    width: u32,
    height: u32,
    stride: u32,
    bpp: u32,
) -> Result<(), ConvertError> {
    check_size(width, height)?;
    let row = u64::from(width) * u64::from(bpp);
    if u64::from(stride) < row {
        return Err(ConvertError::Stride { stride, width, bpp });
    }
    let want = u64::from(stride) * u64::from(height - 1) + row;
    if (len as u64) < want {
        return Err(ConvertError::Short {
            got: len,
            want: want as usize,
            width,
            height,
            stride,
        });
    }
    Ok(())
}

/// The rows of a buffer already checked by [`check_buffer`], each `row_bytes` long.
fn rows(src: &[u8], height: u32, stride: u32, row_bytes: usize) -> impl Iterator<Item = &[u8]> {
    (0..height as usize).filter_map(move |r| {
        let start = r * stride as usize;
        src.get(start..start + row_bytes)
    })
}

/// YUYV 4:2:2 (`Y0 U Y1 V` per two pixels) to RGB8, BT.601 limited range (what V4L2
/// reports for YUYV from webcams and vivid: `V4L2_COLORSPACE_SMPTE170M`/`SRGB`, limited
/// quantization). `dst` is replaced by `width × height × 3` bytes.
pub fn yuyv_to_rgb(
    src: &[u8],
    width: u32,
    height: u32,
    stride: u32,
    dst: &mut Vec<u8>,
) -> Result<PixelFormat, ConvertError> {
    if !width.is_multiple_of(2) {
        return Err(ConvertError::OddWidth(width));
    }
    check_buffer(src.len(), width, height, stride, 2)?;
    dst.clear();
    dst.reserve(width as usize * height as usize * 3);
    for row in rows(src, height, stride, width as usize * 2) {
        for px in row.chunks_exact(4) {
            let (y0, u, y1, v) = (px[0], px[1], px[2], px[3]);
            dst.extend_from_slice(&ycbcr_to_rgb(y0, u, v));
            dst.extend_from_slice(&ycbcr_to_rgb(y1, u, v));
        }
    }
    Ok(PixelFormat::Rgb8)
}

/// One BT.601 limited-range Y'CbCr sample to R'G'B' (integer form of the standard's
/// matrix, 8 fractional bits).
#[inline]
pub fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = 298 * (i32::from(y) - 16);
    let d = i32::from(cb) - 128;
    let e = i32::from(cr) - 128;
    let clamp = |v: i32| ((v + 128) >> 8).clamp(0, 255) as u8;
    [
        clamp(c + 409 * e),
        clamp(c - 100 * d - 208 * e),
        clamp(c + 516 * d),
    ]
}

/// 8-bit grey (`GREY`) rows to a packed Gray8 frame.
pub fn grey_to_gray8(
    src: &[u8],
    width: u32,
    height: u32,
    stride: u32,
    dst: &mut Vec<u8>,
) -> Result<PixelFormat, ConvertError> {
    check_buffer(src.len(), width, height, stride, 1)?;
    dst.clear();
    dst.reserve(width as usize * height as usize);
    for row in rows(src, height, stride, width as usize) {
        dst.extend_from_slice(row);
    }
    Ok(PixelFormat::Gray8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_black_white_and_primaries_convert_to_their_rgb() {
        // BT.601 limited range: black Y=16, white Y=235, grey chroma 128.
        assert_eq!(ycbcr_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(ycbcr_to_rgb(235, 128, 128), [255, 255, 255]);
        assert_eq!(ycbcr_to_rgb(126, 128, 128), [128, 128, 128]);
        // 100% red, green, blue in BT.601 limited range (ITU-R BT.601 table values).
        let near = |a: [u8; 3], b: [u8; 3]| a.iter().zip(b).all(|(x, y)| x.abs_diff(y) <= 2);
        assert!(
            near(ycbcr_to_rgb(81, 90, 240), [255, 0, 0]),
            "{:?}",
            ycbcr_to_rgb(81, 90, 240)
        );
        assert!(
            near(ycbcr_to_rgb(145, 54, 34), [0, 255, 0]),
            "{:?}",
            ycbcr_to_rgb(145, 54, 34)
        );
        assert!(
            near(ycbcr_to_rgb(41, 240, 110), [0, 0, 255]),
            "{:?}",
            ycbcr_to_rgb(41, 240, 110)
        );
        // Out-of-range codes clamp instead of wrapping.
        assert_eq!(ycbcr_to_rgb(0, 128, 128), [0, 0, 0]);
        assert_eq!(ycbcr_to_rgb(255, 128, 128), [255, 255, 255]);
    }

    #[test]
    fn yuyv_frames_share_chroma_between_pixel_pairs_and_skip_row_padding() {
        // 2x2 px, stride 6 (2 bytes of padding per row).
        let src = [
            16, 128, 235, 128, 0xAA, 0xAA, // black, white
            81, 90, 81, 240, 0xAA, 0xAA, // red, red
        ];
        let mut dst = Vec::new();
        assert_eq!(yuyv_to_rgb(&src, 2, 2, 6, &mut dst), Ok(PixelFormat::Rgb8));
        assert_eq!(dst.len(), 12);
        assert_eq!(&dst[0..6], &[0, 0, 0, 255, 255, 255]);
        assert!(dst[6] > 250 && dst[7] < 3 && dst[8] < 3, "{dst:?}");
        assert_eq!(&dst[6..9], &dst[9..12]);
        // The last row need not be padded.
        assert!(yuyv_to_rgb(&src[..10], 2, 2, 6, &mut dst).is_ok());
    }

    #[test]
    fn yuyv_buffers_that_do_not_hold_the_frame_are_refused() {
        let mut dst = Vec::new();
        let src = [0u8; 16];
        assert!(matches!(
            yuyv_to_rgb(&src, 4, 3, 8, &mut dst),
            Err(ConvertError::Short {
                got: 16,
                want: 24,
                ..
            })
        ));
        assert_eq!(
            yuyv_to_rgb(&src, 4, 2, 7, &mut dst),
            Err(ConvertError::Stride {
                stride: 7,
                width: 4,
                bpp: 2
            })
        );
        assert_eq!(
            yuyv_to_rgb(&src, 3, 2, 8, &mut dst),
            Err(ConvertError::OddWidth(3))
        );
        assert!(matches!(
            yuyv_to_rgb(&src, 0, 2, 8, &mut dst),
            Err(ConvertError::Size { .. })
        ));
        assert!(matches!(
            yuyv_to_rgb(&src, 20000, 2, 40000, &mut dst),
            Err(ConvertError::Size { .. })
        ));
        // A huge claimed size with a small buffer neither allocates it nor panics.
        assert!(matches!(
            yuyv_to_rgb(&src, 8192, 8192, u32::MAX, &mut dst),
            Err(ConvertError::Short { .. })
        ));
    }

    #[test]
    fn grey_rows_are_copied_without_their_padding() {
        let src = [1, 2, 3, 0, 4, 5, 6, 0];
        let mut dst = Vec::new();
        assert_eq!(
            grey_to_gray8(&src, 3, 2, 4, &mut dst),
            Ok(PixelFormat::Gray8)
        );
        assert_eq!(dst, [1, 2, 3, 4, 5, 6]);
        assert!(matches!(
            grey_to_gray8(&src[..6], 3, 2, 4, &mut dst),
            Err(ConvertError::Short {
                got: 6,
                want: 7,
                ..
            })
        ));
        assert!(matches!(
            grey_to_gray8(&src, 3, 2, 2, &mut dst),
            Err(ConvertError::Stride { .. })
        ));
    }

    #[test]
    fn arbitrary_sizes_and_buffers_never_panic() {
        let mut dst = Vec::new();
        let mut seed = 0x1234_5678_u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for _ in 0..2000 {
            let w = (next() % 70) as u32;
            let h = (next() % 70) as u32;
            let stride = (next() % 300) as u32;
            let len = (next() % 5000) as usize;
            let src = vec![(next() & 0xff) as u8; len];
            let _ = yuyv_to_rgb(&src, w, h, stride, &mut dst);
            let _ = grey_to_gray8(&src, w, h, stride, &mut dst);
            let _ = decode_mjpeg(&src, w, h, &mut dst);
        }
    }
}
