//! The schema fingerprint: a hash of the message definitions' source text.
//!
//! iceoryx2 already refuses a peer whose payload type name, size or alignment differ. The
//! fingerprint catches the rest: a field renamed, reordered or re-typed without changing the
//! size, or a changed meaning in a comment-documented unit. Any edit of `messages.rs` or
//! `cell_messages.rs` gives a
//! new fingerprint, so two processes built from different sources never share a service.

/// Bumped by hand on deliberate, documented wire changes (it is also part of type names).
pub const SCHEMA_VERSION: u32 = 1;

/// FNV-1a over the message source and the version, computed at compile time.
pub const SCHEMA_FINGERPRINT: u64 = fnv1a(
    include_bytes!("cell_messages.rs"),
    fnv1a(include_bytes!("messages.rs"), SCHEMA_VERSION as u64),
);

const fn fnv1a(bytes: &[u8], seed: u64) -> u64 {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    let mut i = 0;
    while i < bytes.len() {
        hash ^= bytes[i] as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        i += 1;
    }
    hash
}

/// The fingerprint as the attribute value services carry (16 hex digits).
pub fn fingerprint_hex(fingerprint: u64) -> String {
    format!("{fingerprint:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprint_depends_on_every_byte() {
        assert_ne!(fnv1a(b"pub x: u32", 1), fnv1a(b"pub y: u32", 1));
        assert_ne!(fnv1a(b"same", 1), fnv1a(b"same", 2));
        assert_eq!(fingerprint_hex(0xab).len(), 16);
    }
}
