//! Motion-JPEG frames to RGB8.
//!
//! Many USB cameras send MJPEG frames without Huffman tables (no DHT segment): the AVI
//! MJPEG convention is that the standard tables of JPEG Annex K.3 apply. The decoder (zune
//! through `image`) fills them in only when the frame carries the `AVI1` APP0 marker, so a
//! frame without DHT gets the standard tables inserted after its SOI here.

use std::borrow::Cow;
use std::io::Cursor;

use image::ImageDecoder;
use image::codecs::jpeg::JpegDecoder;
use shm_schema::PixelFormat;

use crate::convert::{ConvertError, check_size};

/// A compressed frame larger than this many bytes per pixel (plus a header allowance) is
/// refused unread: no real JPEG is bigger than its raw RGB.
const MAX_JPEG_BYTES_PER_PIXEL: u64 = 4;
const JPEG_HEADER_ALLOWANCE: u64 = 1 << 20;

/// Decodes one MJPEG/JPEG frame of exactly `width × height` px into packed RGB8 in `dst`
/// (grey JPEGs are expanded).
pub fn decode_mjpeg(
    src: &[u8],
    width: u32,
    height: u32,
    dst: &mut Vec<u8>,
) -> Result<PixelFormat, ConvertError> {
    check_size(width, height)?;
    let most =
        u64::from(width) * u64::from(height) * MAX_JPEG_BYTES_PER_PIXEL + JPEG_HEADER_ALLOWANCE;
    if src.len() as u64 > most {
        return Err(ConvertError::Jpeg(format!(
            "{} bytes for a {width}x{height} px frame: more than {most}",
            src.len()
        )));
    }
    let bytes: Cow<[u8]> = if has_huffman_tables(src) {
        Cow::Borrowed(src)
    } else {
        Cow::Owned(with_standard_tables(src))
    };
    let jpeg = |e: image::ImageError| ConvertError::Jpeg(e.to_string());
    let mut decoder = JpegDecoder::new(Cursor::new(bytes.as_ref())).map_err(jpeg)?;
    let (w, h) = decoder.dimensions();
    if (w, h) != (width, height) {
        return Err(ConvertError::JpegSize {
            got_w: w,
            got_h: h,
            want_w: width,
            want_h: height,
        });
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    limits.max_alloc = Some(u64::from(width) * u64::from(height) * 8 + JPEG_HEADER_ALLOWANCE);
    decoder.set_limits(limits).map_err(jpeg)?;
    match decoder.color_type() {
        image::ColorType::Rgb8 => {
            dst.clear();
            dst.resize(width as usize * height as usize * 3, 0);
            decoder.read_image(dst).map_err(jpeg)?;
        }
        _ => {
            let img = image::DynamicImage::from_decoder(decoder).map_err(jpeg)?;
            *dst = img.into_rgb8().into_raw();
        }
    }
    Ok(PixelFormat::Rgb8)
}

/// Whether a DHT segment comes before the first scan. A frame whose markers cannot be
/// walked counts as having them: the decoder then reports what is wrong.
pub fn has_huffman_tables(jpeg: &[u8]) -> bool {
    if jpeg.get(..2) != Some(&[0xFF, 0xD8]) {
        return true;
    }
    let mut at = 2;
    while let (Some(&ff), Some(&marker)) = (jpeg.get(at), jpeg.get(at + 1)) {
        if ff != 0xFF {
            return true;
        }
        match marker {
            0xC4 => return true,
            0xDA => return false, // start of scan: no tables before it
            0xFF => at += 1,      // fill byte
            0x01 | 0xD0..=0xD7 => at += 2,
            _ => {
                let Some(len) = jpeg.get(at + 2..at + 4) else {
                    return true;
                };
                at += 2 + usize::from(u16::from_be_bytes([len[0], len[1]]));
            }
        }
    }
    true
}

/// The frame with the standard DHT segment inserted after its SOI.
fn with_standard_tables(jpeg: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(jpeg.len() + STANDARD_DHT_LEN + 4);
    out.extend_from_slice(&[0xFF, 0xD8, 0xFF, 0xC4]);
    let len = (2 + STANDARD_DHT_LEN) as u16;
    out.extend_from_slice(&len.to_be_bytes());
    for (class_id, lengths, values) in [
        (0x00, &LUMA_DC_LENGTHS, &DC_VALUES[..]),
        (0x10, &LUMA_AC_LENGTHS, &LUMA_AC_VALUES[..]),
        (0x01, &CHROMA_DC_LENGTHS, &DC_VALUES[..]),
        (0x11, &CHROMA_AC_LENGTHS, &CHROMA_AC_VALUES[..]),
    ] {
        out.push(class_id);
        out.extend_from_slice(lengths);
        out.extend_from_slice(values);
    }
    out.extend_from_slice(jpeg.get(2..).unwrap_or_default());
    out
}

/// Bytes of the four tables (class/id byte, 16 code-length counts, values each).
const STANDARD_DHT_LEN: usize = 4 * 17 + 12 + 162 + 12 + 162;

// JPEG Annex K.3, tables K.3 to K.6.
const LUMA_DC_LENGTHS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const CHROMA_DC_LENGTHS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const LUMA_AC_LENGTHS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D];
const LUMA_AC_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1, 0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16, 0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7,
    0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5,
    0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE1, 0xE2,
    0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];
const CHROMA_AC_LENGTHS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const CHROMA_AC_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52, 0xF0,
    0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5,
    0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3,
    0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8,
    0xF9, 0xFA,
];

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A colourful test picture encoded as a baseline JPEG (the encoder writes the standard
    /// Annex K tables).
    pub(crate) fn test_jpeg(width: u32, height: u32, grey: bool) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([
                (x * 255 / width) as u8,
                (y * 255 / height) as u8,
                ((x ^ y) * 8) as u8,
            ])
        });
        let mut out = Vec::new();
        let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90);
        if grey {
            image::DynamicImage::ImageRgb8(img)
                .into_luma8()
                .write_with_encoder(enc)
                .unwrap();
        } else {
            img.write_with_encoder(enc).unwrap();
        }
        out
    }

    /// The JPEG without its DHT segments, as many webcams send it.
    fn strip_huffman_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut at = 2;
        loop {
            assert_eq!(jpeg[at], 0xFF);
            let marker = jpeg[at + 1];
            if marker == 0xDA {
                out.extend_from_slice(&jpeg[at..]);
                return out;
            }
            let len = usize::from(u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]));
            if marker != 0xC4 {
                out.extend_from_slice(&jpeg[at..at + 2 + len]);
            }
            at += 2 + len;
        }
    }

    #[test]
    fn a_jpeg_decodes_to_its_size_in_rgb() {
        let jpeg = test_jpeg(64, 48, false);
        let mut dst = Vec::new();
        assert_eq!(decode_mjpeg(&jpeg, 64, 48, &mut dst), Ok(PixelFormat::Rgb8));
        assert_eq!(dst.len(), 64 * 48 * 3);
        // The gradient survives the compression.
        let red = |x: usize, y: usize| dst[(y * 64 + x) * 3];
        assert!(
            red(2, 24) < 30 && red(61, 24) > 225,
            "{} {}",
            red(2, 24),
            red(61, 24)
        );
        let grey = test_jpeg(64, 48, true);
        assert_eq!(decode_mjpeg(&grey, 64, 48, &mut dst), Ok(PixelFormat::Rgb8));
        assert_eq!(dst.len(), 64 * 48 * 3);
        assert_eq!(dst[300], dst[301]);
    }

    #[test]
    fn an_mjpeg_frame_without_huffman_tables_decodes_with_the_standard_ones() {
        let jpeg = test_jpeg(64, 48, false);
        assert!(has_huffman_tables(&jpeg));
        let bare = strip_huffman_tables(&jpeg);
        assert!(!has_huffman_tables(&bare));
        assert!(bare.len() < jpeg.len());
        let (mut full, mut from_bare) = (Vec::new(), Vec::new());
        decode_mjpeg(&jpeg, 64, 48, &mut full).unwrap();
        decode_mjpeg(&bare, 64, 48, &mut from_bare).unwrap();
        assert_eq!(
            full, from_bare,
            "the inserted tables are the encoder's standard ones"
        );
        assert!(has_huffman_tables(&with_standard_tables(&bare)));
    }

    #[test]
    fn jpegs_of_another_size_or_broken_ones_are_refused() {
        let jpeg = test_jpeg(64, 48, false);
        let mut dst = Vec::new();
        assert_eq!(
            decode_mjpeg(&jpeg, 640, 480, &mut dst),
            Err(ConvertError::JpegSize {
                got_w: 64,
                got_h: 48,
                want_w: 640,
                want_h: 480
            })
        );
        // Cut in the headers: refused; cut in the scan: no panic (the decoder may fill in).
        for cut in [0, 1, 2, 10, 100, jpeg.len() / 2, jpeg.len() - 3] {
            let r = decode_mjpeg(&jpeg[..cut], 64, 48, &mut dst);
            assert!(cut > 100 || r.is_err(), "{cut} bytes decoded");
        }
        assert!(matches!(
            decode_mjpeg(b"not a jpeg", 64, 48, &mut dst),
            Err(ConvertError::Jpeg(_))
        ));
        let huge = vec![0u8; 64 * 48 * 4 + (1 << 20) + 1];
        assert!(
            matches!(decode_mjpeg(&huge, 64, 48, &mut dst), Err(ConvertError::Jpeg(m)) if m.contains("more than"))
        );
        // Walking garbage markers never reads out of bounds.
        for garbage in [
            &[0xFF, 0xD8, 0xFF][..],
            &[0xFF, 0xD8, 0xFF, 0xE0, 0xFF, 0xFF],
            &[0xFF, 0xD8, 0x00],
        ] {
            assert!(has_huffman_tables(garbage));
        }
    }
}
