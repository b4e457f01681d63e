//! A UART's transmit FIFO, for the emulated serial devices: bytes queue here and go out as
//! fast as the line takes them.

use super::EmulatorError;
use crate::serial::SerialLink;

/// Bytes of a device's transmit FIFO, `N` at most.
#[derive(Debug)]
pub(crate) struct TxFifo<const N: usize> {
    bytes: [u8; N],
    len: usize,
}

impl<const N: usize> TxFifo<N> {
    pub(crate) fn new() -> Self {
        Self {
            bytes: [0; N],
            len: 0,
        }
    }

    /// Bytes waiting.
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// Queues as much of `bytes` as fits; returns how many did.
    pub(crate) fn push_some(&mut self, bytes: &[u8]) -> usize {
        let n = bytes.len().min(N - self.len);
        self.bytes[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        n
    }

    /// Queues all of `bytes`, or nothing when they do not all fit (a frame is never sent in
    /// part). Returns whether they were queued.
    pub(crate) fn push_whole(&mut self, bytes: &[u8]) -> bool {
        if N - self.len < bytes.len() {
            return false;
        }
        self.push_some(bytes) == bytes.len()
    }

    /// Writes what the line accepts now.
    pub(crate) fn flush(
        &mut self,
        link: &mut impl SerialLink,
        device: &'static str,
    ) -> Result<(), EmulatorError> {
        while self.len > 0 {
            let n = link
                .write(&self.bytes[..self.len])
                .map_err(|source| EmulatorError::Serial { device, source })?;
            if n == 0 {
                break;
            }
            let n = n.min(self.len);
            self.bytes.copy_within(n..self.len, 0);
            self.len -= n;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_pushes_never_split_and_partial_ones_fill_up() {
        let mut f = TxFifo::<4>::new();
        assert!(f.push_whole(&[1, 2, 3]));
        assert!(!f.push_whole(&[4, 5]), "does not fit whole");
        assert_eq!(f.len(), 3);
        assert_eq!(f.push_some(&[4, 5]), 1);
        assert_eq!(f.len(), 4);
        assert_eq!(&f.bytes, &[1, 2, 3, 4]);
    }
}
