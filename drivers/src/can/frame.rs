//! A classic CAN 2.0 data frame, validated on construction.

/// An 11-bit standard or 29-bit extended identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CanId {
    Standard(u16),
    Extended(u32),
}

impl CanId {
    pub const STANDARD_MAX: u16 = 0x7FF;
    pub const EXTENDED_MAX: u32 = 0x1FFF_FFFF;

    /// A standard id, or an error when it does not fit in 11 bits.
    pub fn standard(id: u16) -> Result<Self, FrameError> {
        if id > Self::STANDARD_MAX {
            return Err(FrameError::IdOutOfRange(id as u32));
        }
        Ok(Self::Standard(id))
    }

    /// An extended id, or an error when it does not fit in 29 bits.
    pub fn extended(id: u32) -> Result<Self, FrameError> {
        if id > Self::EXTENDED_MAX {
            return Err(FrameError::IdOutOfRange(id));
        }
        Ok(Self::Extended(id))
    }

    /// The numeric id without the format flag.
    pub fn raw(self) -> u32 {
        match self {
            Self::Standard(id) => id as u32,
            Self::Extended(id) => id,
        }
    }

    /// SocketCAN `can_id` encoding: bit 31 set for extended ids.
    pub fn to_socketcan(self) -> u32 {
        match self {
            Self::Standard(id) => id as u32,
            Self::Extended(id) => id | 0x8000_0000,
        }
    }

    /// Decodes a SocketCAN `can_id`; remote and error frames are refused.
    pub fn from_socketcan(raw: u32) -> Result<Self, FrameError> {
        if raw & 0x4000_0000 != 0 {
            return Err(FrameError::RemoteFrame);
        }
        // CAN_ERR_FLAG (bit 29) lies outside every 29-bit id: an error frame whatever the
        // format bit says.
        if raw & 0x2000_0000 != 0 {
            return Err(FrameError::ErrorFrame);
        }
        if raw & 0x8000_0000 != 0 {
            Self::extended(raw & 0x1FFF_FFFF)
        } else {
            u16::try_from(raw)
                .map_err(|_| FrameError::IdOutOfRange(raw))
                .and_then(Self::standard)
        }
    }
}

/// Why bytes could not become a [`CanFrame`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("CAN id {0:#x} does not fit its format (11 or 29 bits)")]
    IdOutOfRange(u32),
    #[error("CAN data length {0} exceeds 8 bytes")]
    TooLong(usize),
    #[error("remote transmission request frames are not used by the cell")]
    RemoteFrame,
    #[error("error frame")]
    ErrorFrame,
}

/// A classic CAN data frame: id and 0..=8 data bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    id: CanId,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A data frame; `data` longer than 8 bytes is an error.
    pub fn new(id: CanId, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut bytes = [0u8; 8];
        bytes[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            len: data.len() as u8,
            data: bytes,
        })
    }

    pub fn id(&self) -> CanId {
        self.id
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_range_checked() {
        assert!(CanId::standard(0x7FF).is_ok());
        assert_eq!(CanId::standard(0x800), Err(FrameError::IdOutOfRange(0x800)));
        assert!(CanId::extended(0x1FFF_FFFF).is_ok());
        assert!(CanId::extended(0x2000_0000).is_err());
    }

    #[test]
    fn socketcan_encoding_round_trips_and_refuses_rtr_and_error_frames() {
        for id in [CanId::Standard(0x123), CanId::Extended(0x1ABC_DEF0)] {
            assert_eq!(CanId::from_socketcan(id.to_socketcan()), Ok(id));
        }
        assert_eq!(
            CanId::from_socketcan(0x4000_0123),
            Err(FrameError::RemoteFrame)
        );
        assert_eq!(
            CanId::from_socketcan(0x2000_0004),
            Err(FrameError::ErrorFrame)
        );
        assert!(CanId::from_socketcan(0x0000_0800).is_err());
        // Regression: CAN_ERR_FLAG | CAN_EFF_FLAG was taken for an extended data frame.
        assert_eq!(
            CanId::from_socketcan(0xA000_0004),
            Err(FrameError::ErrorFrame)
        );
    }

    #[test]
    fn frames_hold_at_most_eight_bytes() {
        let id = CanId::Standard(1);
        assert_eq!(CanFrame::new(id, &[1, 2, 3]).unwrap().data(), &[1, 2, 3]);
        assert_eq!(CanFrame::new(id, &[0; 9]), Err(FrameError::TooLong(9)));
    }
}
