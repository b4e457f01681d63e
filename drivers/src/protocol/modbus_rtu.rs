//! Modbus RTU framing on a serial line: the subset an electric gripper needs.
//!
//! An RTU frame (application data unit, ADU) is at most 256 bytes:
//!
//! | bytes | field |
//! | --- | --- |
//! | 0 | unit address: 1–247, or 0 = broadcast (writes only, never answered) |
//! | 1 | function code; a server sets bit 7 (`fc | 0x80`) in an exception response |
//! | 2 .. n-2 | data (below), registers big-endian |
//! | n-2, n-1 | CRC-16/MODBUS over bytes 0 .. n-2, **low byte first** |
//!
//! | function | request data | response data | frame length (request / response) |
//! | --- | --- | --- | --- |
//! | `0x03` read holding registers | address u16, count u16 (1–125) | byte count u8 (= 2·count), registers | 8 / 5 + 2·count |
//! | `0x04` read input registers | address u16, count u16 (1–125) | byte count u8, registers | 8 / 5 + 2·count |
//! | `0x06` write single register | address u16, value u16 | echo of the request | 8 / 8 |
//! | `0x10` write multiple registers | address u16, count u16 (1–123), byte count u8, registers | address u16, count u16 | 9 + 2·count / 8 |
//! | exception (`fc | 0x80`) | — | exception code u8 | — / 5 |
//!
//! **Frame end.** On the wire a frame ends when the line stays silent for 3.5 character times
//! (t3.5: 11 bits per character, so 38.5 bits at the configured baud; a fixed 1.75 ms above
//! 19200 baud, as the Modbus serial line specification recommends). The decoders here are
//! told the time of each `push` and each `next_*` call (`now_ns`, any monotonic base) and use
//! t3.5 both ways: a frame whose length the function code determines (every code in the
//! table, and the fixed-length codes `0x01`, `0x02`, `0x05`, `0x0F` of other devices) is
//! finished as soon as its last byte is in, without waiting; a frame with a code of unknown
//! length is finished by the silence; and a frame cut short by a silence is discarded
//! (counted as truncated). The t1.5 inter-character limit is not enforced (most masters do
//! not either; a pseudo-terminal or a USB adapter delivers bytes in bursts anyway).
//!
//! **Resynchronisation.** After a bad CRC or a byte that cannot start a frame, the decoder
//! drops one byte and hunts for the next frame start, without waiting for a silence; while
//! hunting, a function code of unknown length counts as garbage too. A frame start whose
//! claimed length is not yet in waits for its bytes or for the silence; at the silence, if
//! the bytes are not one good frame, the decoder looks inside them for a complete frame with
//! a good CRC (garbage in front of a frame then costs one t3.5, never the frame) and drops
//! the rest. Looking ahead only at a silence keeps a frame still arriving from being cut
//! by a chance CRC match inside it. Skipped bytes count as garbage; a CRC failure counts as a
//! bad CRC only for a frame that started at a frame boundary (after a silence or a good
//! frame), so hunting through garbage does not inflate that count.
//!
//! Decoders never panic, never allocate, and keep at most one ADU (256 bytes) buffered.

use core::fmt;

/// Largest RTU frame: address + 253-byte PDU + CRC.
pub const MAX_ADU_LEN: usize = 256;
/// Most registers one read may ask for.
pub const MAX_READ_REGISTERS: u16 = 125;
/// Most registers one write-multiple may carry.
pub const MAX_WRITE_REGISTERS: u16 = 123;
/// The broadcast unit address (writes only; servers never answer it).
pub const BROADCAST: u8 = 0;
/// Highest individual unit address.
pub const MAX_UNIT: u8 = 247;

/// Function code: read holding registers.
pub const FC_READ_HOLDING: u8 = 0x03;
/// Function code: read input registers.
pub const FC_READ_INPUT: u8 = 0x04;
/// Function code: write single register.
pub const FC_WRITE_SINGLE: u8 = 0x06;
/// Function code: write multiple registers.
pub const FC_WRITE_MULTIPLE: u8 = 0x10;
/// Bit a server sets in the function code of an exception response.
pub const EXCEPTION_BIT: u8 = 0x80;

/// Fixed t3.5 above 19200 baud, as the specification recommends.
const FIXED_T35_NS: u64 = 1_750_000;
/// Bits per RTU character (start, 8 data, parity or second stop, stop).
const BITS_PER_CHAR: u64 = 11;

pub use super::crc::crc16_modbus;

/// The 3.5-character silent interval that ends a frame at `baud`, in nanoseconds
/// (1.75 ms above 19200 baud). Baud 0 is treated as 1.
pub fn silent_interval_ns(baud: u32) -> u64 {
    if baud > 19_200 {
        FIXED_T35_NS
    } else {
        // 3.5 characters = 38.5 bits.
        (BITS_PER_CHAR * 35 * 100_000_000) / u64::from(baud.max(1))
    }
}

/// A register block of a request or response (at most 125 registers).
pub type Registers = heapless::Vec<u16, 125>;

/// Modbus exception codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ExceptionCode {
    /// 0x01: the function code is not supported.
    IllegalFunction,
    /// 0x02: the address (or address + count) is outside the server's map.
    IllegalDataAddress,
    /// 0x03: a value in the request is not allowed (e.g. a register count).
    IllegalDataValue,
    /// 0x04: the server failed while performing the action.
    ServerDeviceFailure,
    /// 0x05: accepted, will take long.
    Acknowledge,
    /// 0x06: busy with a long command; retry later.
    ServerDeviceBusy,
    /// 0x08: memory parity error.
    MemoryParityError,
    /// 0x0A: gateway path unavailable.
    GatewayPathUnavailable,
    /// 0x0B: gateway target failed to respond.
    GatewayTargetFailed,
    /// Any other code.
    Other(u8),
}

impl ExceptionCode {
    /// The code from its wire byte.
    pub fn from_raw(raw: u8) -> Self {
        match raw {
            0x01 => Self::IllegalFunction,
            0x02 => Self::IllegalDataAddress,
            0x03 => Self::IllegalDataValue,
            0x04 => Self::ServerDeviceFailure,
            0x05 => Self::Acknowledge,
            0x06 => Self::ServerDeviceBusy,
            0x08 => Self::MemoryParityError,
            0x0A => Self::GatewayPathUnavailable,
            0x0B => Self::GatewayTargetFailed,
            other => Self::Other(other),
        }
    }

    /// The wire byte.
    pub fn raw(self) -> u8 {
        match self {
            Self::IllegalFunction => 0x01,
            Self::IllegalDataAddress => 0x02,
            Self::IllegalDataValue => 0x03,
            Self::ServerDeviceFailure => 0x04,
            Self::Acknowledge => 0x05,
            Self::ServerDeviceBusy => 0x06,
            Self::MemoryParityError => 0x08,
            Self::GatewayPathUnavailable => 0x0A,
            Self::GatewayTargetFailed => 0x0B,
            Self::Other(raw) => raw,
        }
    }
}

impl fmt::Display for ExceptionCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            Self::IllegalFunction => "illegal function",
            Self::IllegalDataAddress => "illegal data address",
            Self::IllegalDataValue => "illegal data value",
            Self::ServerDeviceFailure => "server device failure",
            Self::Acknowledge => "acknowledge",
            Self::ServerDeviceBusy => "server device busy",
            Self::MemoryParityError => "memory parity error",
            Self::GatewayPathUnavailable => "gateway path unavailable",
            Self::GatewayTargetFailed => "gateway target device failed to respond",
            Self::Other(_) => "unknown exception",
        };
        write!(f, "exception 0x{:02X} ({name})", self.raw())
    }
}

/// A request PDU (what a client asks a server).
///
/// Register blocks are held inline (no allocation), so the write variant is the large one.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Request {
    /// 0x03: read `count` holding registers from `address`.
    ReadHoldingRegisters {
        /// First register.
        address: u16,
        /// How many (1–125).
        count: u16,
    },
    /// 0x04: read `count` input registers from `address`.
    ReadInputRegisters {
        /// First register.
        address: u16,
        /// How many (1–125).
        count: u16,
    },
    /// 0x06: write one holding register.
    WriteSingleRegister {
        /// The register.
        address: u16,
        /// Its new value.
        value: u16,
    },
    /// 0x10: write consecutive holding registers from `address`.
    WriteMultipleRegisters {
        /// First register.
        address: u16,
        /// The values (1–123).
        values: Registers,
    },
}

impl Request {
    /// The function code.
    pub fn function(&self) -> u8 {
        match self {
            Self::ReadHoldingRegisters { .. } => FC_READ_HOLDING,
            Self::ReadInputRegisters { .. } => FC_READ_INPUT,
            Self::WriteSingleRegister { .. } => FC_WRITE_SINGLE,
            Self::WriteMultipleRegisters { .. } => FC_WRITE_MULTIPLE,
        }
    }

    /// Whether the request writes (only writes may be broadcast).
    pub fn is_write(&self) -> bool {
        matches!(
            self,
            Self::WriteSingleRegister { .. } | Self::WriteMultipleRegisters { .. }
        )
    }
}

/// A response PDU (what a server answers).
///
/// Register blocks are held inline (no allocation), so the read variants are the large ones.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Response {
    /// 0x03: the registers read.
    ReadHoldingRegisters {
        /// The values, in address order.
        values: Registers,
    },
    /// 0x04: the registers read.
    ReadInputRegisters {
        /// The values, in address order.
        values: Registers,
    },
    /// 0x06: echo of the write.
    WriteSingleRegister {
        /// The register written.
        address: u16,
        /// The value written.
        value: u16,
    },
    /// 0x10: what was written.
    WriteMultipleRegisters {
        /// First register written.
        address: u16,
        /// How many.
        count: u16,
    },
    /// `function | 0x80`: the server refused or failed the request.
    Exception {
        /// The function code of the request (bit 7 clear).
        function: u8,
        /// Why.
        code: ExceptionCode,
    },
}

impl Response {
    /// The function code of the request this answers (bit 7 clear for exceptions too).
    pub fn function(&self) -> u8 {
        match self {
            Self::ReadHoldingRegisters { .. } => FC_READ_HOLDING,
            Self::ReadInputRegisters { .. } => FC_READ_INPUT,
            Self::WriteSingleRegister { .. } => FC_WRITE_SINGLE,
            Self::WriteMultipleRegisters { .. } => FC_WRITE_MULTIPLE,
            Self::Exception { function, .. } => *function & !EXCEPTION_BIT,
        }
    }
}

/// A decoded request and the unit it was addressed to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestFrame {
    /// 0 = broadcast, 1–247 = one unit.
    pub unit: u8,
    /// The request.
    pub request: Request,
}

/// A decoded response and the unit that sent it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResponseFrame {
    /// The answering unit (1–247).
    pub unit: u8,
    /// The response.
    pub response: Response,
}

/// One encoded RTU frame, CRC included.
#[derive(Clone, PartialEq, Eq)]
pub struct Adu {
    bytes: [u8; MAX_ADU_LEN],
    len: usize,
}

impl fmt::Debug for Adu {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Adu({:02X?})", self.as_bytes())
    }
}

impl Default for Adu {
    fn default() -> Self {
        Self::new()
    }
}

impl Adu {
    /// An empty frame.
    pub const fn new() -> Self {
        Self {
            bytes: [0; MAX_ADU_LEN],
            len: 0,
        }
    }

    /// The bytes to send.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// Mutable bytes, e.g. to corrupt a frame on purpose in an emulator.
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut self.bytes[..self.len]
    }

    /// Frame length in bytes.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the frame is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn put(&mut self, b: u8) {
        // Callers bound every frame below MAX_ADU_LEN - 2 before adding the CRC.
        if self.len < MAX_ADU_LEN {
            self.bytes[self.len] = b;
            self.len += 1;
        }
    }

    fn put_u16(&mut self, v: u16) {
        let [hi, lo] = v.to_be_bytes();
        self.put(hi);
        self.put(lo);
    }

    fn finish(mut self) -> Self {
        let crc = crc16_modbus(self.as_bytes());
        let [lo, hi] = crc.to_le_bytes();
        self.put(lo);
        self.put(hi);
        self
    }
}

/// Why a request or response could not be encoded; nothing was produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// Unit addresses are 0 (broadcast) and 1–247 (responses: 1–247).
    #[error("Modbus RTU: unit address {0} is outside 1-247 (0 = broadcast, requests only)")]
    InvalidUnit(u8),
    /// Reads cannot be broadcast.
    #[error("Modbus RTU: function 0x{function:02X} reads and cannot be broadcast (unit 0)")]
    BroadcastRead {
        /// The function code.
        function: u8,
    },
    /// A register count outside its bounds.
    #[error("Modbus RTU: function 0x{function:02X} with {count} registers (allowed 1-{max})")]
    RegisterCount {
        /// The function code.
        function: u8,
        /// The count asked for.
        count: usize,
        /// The largest allowed.
        max: u16,
    },
    /// address + count runs past register 0xFFFF.
    #[error("Modbus RTU: registers 0x{address:04X} + {count} run past 0xFFFF")]
    AddressOverflow {
        /// First register.
        address: u16,
        /// How many.
        count: usize,
    },
    /// An exception response needs a function code 1–127 and a non-zero code.
    #[error(
        "Modbus RTU: exception for function 0x{function:02X} with code {code} is not encodable"
    )]
    InvalidException {
        /// The function code.
        function: u8,
        /// The exception code.
        code: u8,
    },
}

fn check_block(function: u8, address: u16, count: usize, max: u16) -> Result<(), EncodeError> {
    if count == 0 || count > usize::from(max) {
        return Err(EncodeError::RegisterCount {
            function,
            count,
            max,
        });
    }
    if usize::from(address) + count > 0x1_0000 {
        return Err(EncodeError::AddressOverflow { address, count });
    }
    Ok(())
}

/// Encodes a request to `unit` (0 = broadcast, writes only).
pub fn encode_request(unit: u8, request: &Request) -> Result<Adu, EncodeError> {
    if unit > MAX_UNIT {
        return Err(EncodeError::InvalidUnit(unit));
    }
    let function = request.function();
    if unit == BROADCAST && !request.is_write() {
        return Err(EncodeError::BroadcastRead { function });
    }
    let mut adu = Adu::new();
    adu.put(unit);
    adu.put(function);
    match request {
        Request::ReadHoldingRegisters { address, count }
        | Request::ReadInputRegisters { address, count } => {
            check_block(function, *address, usize::from(*count), MAX_READ_REGISTERS)?;
            adu.put_u16(*address);
            adu.put_u16(*count);
        }
        Request::WriteSingleRegister { address, value } => {
            adu.put_u16(*address);
            adu.put_u16(*value);
        }
        Request::WriteMultipleRegisters { address, values } => {
            check_block(function, *address, values.len(), MAX_WRITE_REGISTERS)?;
            adu.put_u16(*address);
            // Bounded to 123 above.
            adu.put_u16(values.len() as u16);
            adu.put((values.len() * 2) as u8);
            for v in values {
                adu.put_u16(*v);
            }
        }
    }
    Ok(adu.finish())
}

/// Encodes a response from `unit` (1–247).
pub fn encode_response(unit: u8, response: &Response) -> Result<Adu, EncodeError> {
    if unit == BROADCAST || unit > MAX_UNIT {
        return Err(EncodeError::InvalidUnit(unit));
    }
    let mut adu = Adu::new();
    adu.put(unit);
    match response {
        Response::ReadHoldingRegisters { values } | Response::ReadInputRegisters { values } => {
            let function = response.function();
            if values.is_empty() {
                return Err(EncodeError::RegisterCount {
                    function,
                    count: 0,
                    max: MAX_READ_REGISTERS,
                });
            }
            adu.put(function);
            // At most 125 registers (the Registers capacity): 250 bytes.
            adu.put((values.len() * 2) as u8);
            for v in values {
                adu.put_u16(*v);
            }
        }
        Response::WriteSingleRegister { address, value } => {
            adu.put(FC_WRITE_SINGLE);
            adu.put_u16(*address);
            adu.put_u16(*value);
        }
        Response::WriteMultipleRegisters { address, count } => {
            check_block(
                FC_WRITE_MULTIPLE,
                *address,
                usize::from(*count),
                MAX_WRITE_REGISTERS,
            )?;
            adu.put(FC_WRITE_MULTIPLE);
            adu.put_u16(*address);
            adu.put_u16(*count);
        }
        Response::Exception { function, code } => {
            let function = *function & !EXCEPTION_BIT;
            if function == 0 || code.raw() == 0 {
                return Err(EncodeError::InvalidException {
                    function,
                    code: code.raw(),
                });
            }
            adu.put(function | EXCEPTION_BIT);
            adu.put(code.raw());
        }
    }
    Ok(adu.finish())
}

/// What a decoder found wrong. Every variant has already been skipped: call again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// A frame that started at a frame boundary failed its CRC.
    #[error("Modbus RTU: CRC mismatch")]
    BadCrc,
    /// The line went silent (t3.5) before the frame was complete.
    #[error("Modbus RTU: frame cut short by a silent interval after {bytes} bytes")]
    Truncated {
        /// Bytes received.
        bytes: usize,
    },
    /// A well-formed frame with a function this side does not implement (a server answers
    /// it with [`ExceptionCode::IllegalFunction`]).
    #[error("Modbus RTU: unit {unit}: unsupported function 0x{function:02X}")]
    UnsupportedFunction {
        /// The unit address of the frame.
        unit: u8,
        /// The function code.
        function: u8,
    },
    /// A well-formed request whose fields are out of bounds; a server answers it with
    /// `exception` (unless it was broadcast).
    #[error("Modbus RTU: unit {unit}: invalid request 0x{function:02X}: {reason}")]
    InvalidRequest {
        /// The unit address of the frame.
        unit: u8,
        /// The function code.
        function: u8,
        /// The exception a server answers with.
        exception: ExceptionCode,
        /// What is wrong.
        reason: &'static str,
    },
    /// A well-formed response whose fields are inconsistent.
    #[error("Modbus RTU: unit {unit}: invalid response 0x{function:02X}: {reason}")]
    InvalidResponse {
        /// The unit address of the frame.
        unit: u8,
        /// The function code.
        function: u8,
        /// What is wrong.
        reason: &'static str,
    },
}

/// Counters of a decoder, for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames that passed the CRC (valid or not in content).
    pub frames: u64,
    /// Frames that started at a boundary and failed the CRC.
    pub bad_crc: u64,
    /// Frames cut short by a silence.
    pub truncated: u64,
    /// Bytes skipped while hunting for a frame (bad frames' bytes included).
    pub garbage_bytes: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Request,
    Response,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Candidate {
    /// A frame of this many bytes is in the buffer (CRC not checked yet).
    Complete(usize),
    /// The length is known (or will be with more bytes) but not all bytes are in.
    NeedMore,
    /// The function code does not say the length: the frame ends with a silence.
    Undeterminable,
    /// These bytes cannot start a frame.
    Implausible,
}

fn candidate(side: Side, bytes: &[u8]) -> Candidate {
    let Some(&unit) = bytes.first() else {
        return Candidate::NeedMore;
    };
    if unit > MAX_UNIT || (side == Side::Response && unit == BROADCAST) {
        return Candidate::Implausible;
    }
    let Some(&fc) = bytes.get(1) else {
        return Candidate::NeedMore;
    };
    // Length from a count byte at `at`: header + count + trailer.
    let counted = |at: usize, fixed: usize| bytes.get(at).map(|&n| fixed + usize::from(n));
    let len = match (side, fc) {
        (_, 0) => return Candidate::Implausible,
        (Side::Request, fc) if fc & EXCEPTION_BIT != 0 => return Candidate::Implausible,
        (Side::Request, 0x01..=0x06) => Some(8),
        (Side::Request, 0x0F | 0x10) => counted(6, 9),
        (Side::Response, 0x01..=0x04) => counted(2, 5),
        (Side::Response, 0x05 | 0x06 | 0x0F | 0x10) => Some(8),
        (Side::Response, fc) if fc & EXCEPTION_BIT != 0 => Some(5),
        _ => return Candidate::Undeterminable,
    };
    match len {
        None => Candidate::NeedMore,
        Some(len) if len > MAX_ADU_LEN => Candidate::Implausible,
        Some(len) if bytes.len() >= len => Candidate::Complete(len),
        Some(_) => Candidate::NeedMore,
    }
}

fn crc_ok(frame: &[u8]) -> bool {
    match frame.len().checked_sub(2) {
        Some(body) if body >= 2 => {
            crc16_modbus(&frame[..body]) == u16::from_le_bytes([frame[body], frame[body + 1]])
        }
        _ => false,
    }
}

/// The byte-level framer shared by both decoders.
#[derive(Debug, Clone)]
struct Framer {
    side: Side,
    buf: [u8; MAX_ADU_LEN],
    len: usize,
    silence_ns: u64,
    last_rx_ns: Option<u64>,
    /// A silence was seen after the first `boundary` bytes (they form a finished frame).
    boundary: Option<usize>,
    at_frame_start: bool,
    stats: DecoderStats,
}

/// A framer's result; the frame is held inline (no allocation).
#[allow(clippy::large_enum_variant)]
enum Framed {
    Frame(Adu),
    Error(DecodeError),
}

impl Framer {
    fn new(side: Side, baud: u32) -> Self {
        Self {
            side,
            buf: [0; MAX_ADU_LEN],
            len: 0,
            silence_ns: silent_interval_ns(baud),
            last_rx_ns: None,
            boundary: None,
            at_frame_start: true,
            stats: DecoderStats::default(),
        }
    }

    fn space(&self) -> usize {
        MAX_ADU_LEN - self.len
    }

    fn push(&mut self, bytes: &[u8], now_ns: u64) -> usize {
        let n = bytes.len().min(self.space());
        if n == 0 {
            return 0;
        }
        if self.len > 0 && self.boundary.is_none() && self.silent_at(now_ns) {
            self.boundary = Some(self.len);
        }
        self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        self.last_rx_ns = Some(now_ns);
        n
    }

    fn silent_at(&self, now_ns: u64) -> bool {
        match self.last_rx_ns {
            Some(t) => now_ns.saturating_sub(t) >= self.silence_ns,
            None => false,
        }
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.len);
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
        self.boundary = match self.boundary {
            Some(b) if b > n => Some(b - n),
            _ => None,
        };
    }

    fn skip_garbage(&mut self, n: usize) {
        self.stats.garbage_bytes += n as u64;
        self.at_frame_start = false;
        self.drop_front(n);
    }

    /// Offset (≥ 1) of a complete frame with a good CRC within `buf[..end]`.
    fn look_ahead(&self, end: usize) -> Option<usize> {
        (1..end).find(|&i| match candidate(self.side, &self.buf[i..end]) {
            Candidate::Complete(n) => crc_ok(&self.buf[i..i + n]),
            _ => false,
        })
    }

    fn take(&mut self, n: usize) -> Adu {
        let mut adu = Adu::new();
        adu.bytes[..n].copy_from_slice(&self.buf[..n]);
        adu.len = n;
        self.drop_front(n);
        self.stats.frames += 1;
        self.at_frame_start = true;
        adu
    }

    fn next(&mut self, now_ns: u64) -> Option<Framed> {
        loop {
            if self.len == 0 {
                return None;
            }
            // Bytes up to a silence seen inside the buffer form one frame at most.
            let (end, silent) = match self.boundary {
                Some(b) => (b, true),
                None => (self.len, self.silent_at(now_ns)),
            };
            match candidate(self.side, &self.buf[..end]) {
                Candidate::Complete(n) => {
                    if crc_ok(&self.buf[..n]) {
                        return Some(Framed::Frame(self.take(n)));
                    }
                    let counted = self.at_frame_start;
                    self.skip_garbage(1);
                    if counted {
                        self.stats.bad_crc += 1;
                        return Some(Framed::Error(DecodeError::BadCrc));
                    }
                }
                Candidate::Implausible => self.skip_garbage(1),
                // While hunting through garbage, an unknown function is not a frame start.
                Candidate::Undeterminable if !self.at_frame_start => self.skip_garbage(1),
                pending @ (Candidate::NeedMore | Candidate::Undeterminable) => {
                    if pending == Candidate::Undeterminable && end == MAX_ADU_LEN {
                        // Longer than any RTU frame: cannot be one.
                        self.skip_garbage(1);
                        continue;
                    }
                    if !silent {
                        return None;
                    }
                    // The line went silent: these bytes are all the frame there is.
                    if pending == Candidate::Undeterminable && crc_ok(&self.buf[..end]) {
                        return Some(Framed::Frame(self.take(end)));
                    }
                    // Not a frame as a whole, but a frame may follow garbage inside it.
                    if let Some(i) = self.look_ahead(end) {
                        self.skip_garbage(i);
                        continue;
                    }
                    let at_start = self.at_frame_start;
                    self.stats.garbage_bytes += end as u64;
                    self.drop_front(end);
                    self.at_frame_start = true;
                    if at_start && pending == Candidate::Undeterminable && end >= 4 {
                        self.stats.bad_crc += 1;
                        return Some(Framed::Error(DecodeError::BadCrc));
                    }
                    if at_start && end >= 2 {
                        self.stats.truncated += 1;
                        return Some(Framed::Error(DecodeError::Truncated { bytes: end }));
                    }
                }
            }
        }
    }
}

fn be16(b: &[u8], at: usize) -> u16 {
    match (b.get(at), b.get(at + 1)) {
        (Some(&hi), Some(&lo)) => u16::from_be_bytes([hi, lo]),
        _ => 0,
    }
}

/// Parses a CRC-checked request frame.
fn parse_request(frame: &[u8]) -> Result<RequestFrame, DecodeError> {
    let unit = frame.first().copied().unwrap_or(0);
    let function = frame.get(1).copied().unwrap_or(0);
    let invalid = |exception, reason| DecodeError::InvalidRequest {
        unit,
        function,
        exception,
        reason,
    };
    let address = be16(frame, 2);
    let request = match function {
        FC_READ_HOLDING | FC_READ_INPUT => {
            let count = be16(frame, 4);
            if count == 0 || count > MAX_READ_REGISTERS {
                return Err(invalid(
                    ExceptionCode::IllegalDataValue,
                    "read count must be 1-125",
                ));
            }
            if u32::from(address) + u32::from(count) > 0x1_0000 {
                return Err(invalid(
                    ExceptionCode::IllegalDataAddress,
                    "registers run past 0xFFFF",
                ));
            }
            if function == FC_READ_HOLDING {
                Request::ReadHoldingRegisters { address, count }
            } else {
                Request::ReadInputRegisters { address, count }
            }
        }
        FC_WRITE_SINGLE => Request::WriteSingleRegister {
            address,
            value: be16(frame, 4),
        },
        FC_WRITE_MULTIPLE => {
            let count = be16(frame, 4);
            let byte_count = frame.get(6).copied().unwrap_or(0);
            if count == 0 || count > MAX_WRITE_REGISTERS {
                return Err(invalid(
                    ExceptionCode::IllegalDataValue,
                    "write count must be 1-123",
                ));
            }
            if usize::from(byte_count) != usize::from(count) * 2 {
                return Err(invalid(
                    ExceptionCode::IllegalDataValue,
                    "byte count is not twice the register count",
                ));
            }
            if u32::from(address) + u32::from(count) > 0x1_0000 {
                return Err(invalid(
                    ExceptionCode::IllegalDataAddress,
                    "registers run past 0xFFFF",
                ));
            }
            let mut values = Registers::new();
            for i in 0..usize::from(count) {
                // count ≤ 123 < capacity.
                let _ = values.push(be16(frame, 7 + 2 * i));
            }
            Request::WriteMultipleRegisters { address, values }
        }
        _ => return Err(DecodeError::UnsupportedFunction { unit, function }),
    };
    if unit == BROADCAST && !request.is_write() {
        return Err(invalid(
            ExceptionCode::IllegalFunction,
            "reads cannot be broadcast",
        ));
    }
    Ok(RequestFrame { unit, request })
}

/// Parses a CRC-checked response frame.
fn parse_response(frame: &[u8]) -> Result<ResponseFrame, DecodeError> {
    let unit = frame.first().copied().unwrap_or(0);
    let function = frame.get(1).copied().unwrap_or(0);
    let invalid = |reason| DecodeError::InvalidResponse {
        unit,
        function,
        reason,
    };
    let response = match function {
        FC_READ_HOLDING | FC_READ_INPUT => {
            let byte_count = usize::from(frame.get(2).copied().unwrap_or(0));
            if byte_count == 0 || byte_count % 2 != 0 || byte_count > 250 {
                return Err(invalid("byte count must be even and 2-250"));
            }
            let mut values = Registers::new();
            for i in 0..byte_count / 2 {
                // byte_count ≤ 250: at most 125 values.
                let _ = values.push(be16(frame, 3 + 2 * i));
            }
            if function == FC_READ_HOLDING {
                Response::ReadHoldingRegisters { values }
            } else {
                Response::ReadInputRegisters { values }
            }
        }
        FC_WRITE_SINGLE => Response::WriteSingleRegister {
            address: be16(frame, 2),
            value: be16(frame, 4),
        },
        FC_WRITE_MULTIPLE => {
            let count = be16(frame, 4);
            if count == 0 || count > MAX_WRITE_REGISTERS {
                return Err(invalid("write count must be 1-123"));
            }
            Response::WriteMultipleRegisters {
                address: be16(frame, 2),
                count,
            }
        }
        fc if fc & EXCEPTION_BIT != 0 => Response::Exception {
            function: fc & !EXCEPTION_BIT,
            code: ExceptionCode::from_raw(frame.get(2).copied().unwrap_or(0)),
        },
        _ => return Err(DecodeError::UnsupportedFunction { unit, function }),
    };
    Ok(ResponseFrame { unit, response })
}

macro_rules! decoder {
    ($name:ident, $side:expr, $frame:ty, $parse:ident, $next:ident, $doc:literal) => {
        #[doc = $doc]
        ///
        /// Feed received bytes with `push` (at most [`Self::space`] at a time; the rest must
        /// be pushed after draining), then drain with the `next_*` method until it returns
        /// `None`. Both take the current time so the t3.5 silence can end frames.
        #[derive(Debug, Clone)]
        pub struct $name {
            framer: Framer,
        }

        impl $name {
            /// A decoder for a line at `baud` (sets t3.5).
            pub fn new(baud: u32) -> Self {
                Self {
                    framer: Framer::new($side, baud),
                }
            }

            /// Room left in the buffer.
            pub fn space(&self) -> usize {
                self.framer.space()
            }

            /// Bytes buffered, not yet part of a decoded frame.
            pub fn buffered(&self) -> usize {
                self.framer.len
            }

            /// Appends bytes received at `now_ns`; returns how many were taken.
            pub fn push(&mut self, bytes: &[u8], now_ns: u64) -> usize {
                self.framer.push(bytes, now_ns)
            }

            /// The next frame: `None` when more bytes (or a silence) are needed,
            /// `Some(Err)` for a bad frame (already skipped: call again), `Some(Ok)` for a
            /// frame.
            pub fn $next(&mut self, now_ns: u64) -> Option<Result<$frame, DecodeError>> {
                match self.framer.next(now_ns)? {
                    Framed::Frame(adu) => Some($parse(adu.as_bytes())),
                    Framed::Error(e) => Some(Err(e)),
                }
            }

            /// Counters so far.
            pub fn stats(&self) -> DecoderStats {
                self.framer.stats
            }

            /// Drops buffered bytes (counted as garbage), e.g. after a timeout.
            pub fn clear(&mut self) {
                self.framer.stats.garbage_bytes += self.framer.len as u64;
                self.framer.drop_front(self.framer.len);
                self.framer.at_frame_start = true;
            }
        }
    };
}

decoder!(
    RequestDecoder,
    Side::Request,
    RequestFrame,
    parse_request,
    next_request,
    "Server-side incremental decoder of requests; allocation-free, 256-byte buffer."
);
decoder!(
    ResponseDecoder,
    Side::Response,
    ResponseFrame,
    parse_response,
    next_response,
    "Client-side incremental decoder of responses; allocation-free, 256-byte buffer."
);

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const BAUD: u32 = 115_200;

    fn regs(v: &[u16]) -> Registers {
        Registers::from_slice(v).unwrap()
    }

    fn drain_requests(d: &mut RequestDecoder, now: u64) -> Vec<Result<RequestFrame, DecodeError>> {
        let mut out = Vec::new();
        while let Some(r) = d.next_request(now) {
            out.push(r);
        }
        out
    }

    fn drain_responses(
        d: &mut ResponseDecoder,
        now: u64,
    ) -> Vec<Result<ResponseFrame, DecodeError>> {
        let mut out = Vec::new();
        while let Some(r) = d.next_response(now) {
            out.push(r);
        }
        out
    }

    fn feed_responses(
        bytes: &[u8],
        now: u64,
    ) -> (ResponseDecoder, Vec<Result<ResponseFrame, DecodeError>>) {
        let mut d = ResponseDecoder::new(BAUD);
        let mut out = Vec::new();
        let mut rest = bytes;
        while !rest.is_empty() {
            let n = d.push(rest, now);
            rest = &rest[n..];
            out.extend(drain_responses(&mut d, now));
        }
        (d, out)
    }

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16_modbus(b"123456789"), 0x4B37);
    }

    #[test]
    fn known_frame_from_the_specification() {
        // Read 2 holding registers from 0x0000 of unit 1: 01 03 00 00 00 02 C4 0B.
        let adu = encode_request(
            1,
            &Request::ReadHoldingRegisters {
                address: 0,
                count: 2,
            },
        )
        .unwrap();
        assert_eq!(
            adu.as_bytes(),
            &[0x01, 0x03, 0x00, 0x00, 0x00, 0x02, 0xC4, 0x0B]
        );
    }

    #[test]
    fn silent_interval() {
        assert_eq!(silent_interval_ns(115_200), 1_750_000);
        assert_eq!(silent_interval_ns(9600), 4_010_416);
        assert_eq!(silent_interval_ns(19_200), 2_005_208);
    }

    #[test]
    fn requests_round_trip_split_anywhere() {
        let requests = [
            RequestFrame {
                unit: 9,
                request: Request::ReadInputRegisters {
                    address: 2000,
                    count: 3,
                },
            },
            RequestFrame {
                unit: 247,
                request: Request::ReadHoldingRegisters {
                    address: 0xFFFF,
                    count: 1,
                },
            },
            RequestFrame {
                unit: 0,
                request: Request::WriteSingleRegister {
                    address: 1000,
                    value: 0xBEEF,
                },
            },
            RequestFrame {
                unit: 1,
                request: Request::WriteMultipleRegisters {
                    address: 1000,
                    values: (0..123).collect(),
                },
            },
        ];
        let mut bytes = Vec::new();
        for r in &requests {
            bytes.extend_from_slice(encode_request(r.unit, &r.request).unwrap().as_bytes());
        }
        for chunk in [1, 3, 7, 64] {
            let mut d = RequestDecoder::new(BAUD);
            let mut got = Vec::new();
            for c in bytes.chunks(chunk) {
                assert_eq!(d.push(c, 0), c.len());
                got.extend(drain_requests(&mut d, 0));
            }
            let got: Vec<_> = got.into_iter().map(Result::unwrap).collect();
            assert_eq!(got, requests);
            assert_eq!(d.stats().garbage_bytes, 0);
        }
    }

    #[test]
    fn responses_round_trip() {
        let responses = [
            Response::ReadInputRegisters {
                values: regs(&[0x3900, 0x00FF, 0x0A0B]),
            },
            Response::ReadHoldingRegisters {
                values: (0..125).collect(),
            },
            Response::WriteSingleRegister {
                address: 7,
                value: 9,
            },
            Response::WriteMultipleRegisters {
                address: 1000,
                count: 3,
            },
            Response::Exception {
                function: FC_WRITE_MULTIPLE,
                code: ExceptionCode::IllegalDataAddress,
            },
        ];
        let mut bytes = Vec::new();
        for r in &responses {
            bytes.extend_from_slice(encode_response(9, r).unwrap().as_bytes());
        }
        let (d, got) = feed_responses(&bytes, 0);
        let got: Vec<_> = got.into_iter().map(|r| r.unwrap().response).collect();
        assert_eq!(got, responses);
        assert_eq!(d.stats().frames, 5);
    }

    #[test]
    fn encoder_refuses_out_of_bounds() {
        let read = |count| Request::ReadHoldingRegisters { address: 0, count };
        assert!(encode_request(1, &read(125)).is_ok());
        assert!(matches!(
            encode_request(1, &read(126)),
            Err(EncodeError::RegisterCount { count: 126, .. })
        ));
        assert!(encode_request(1, &read(0)).is_err());
        assert_eq!(
            encode_request(0, &read(1)),
            Err(EncodeError::BroadcastRead { function: 3 })
        );
        assert_eq!(
            encode_request(248, &read(1)),
            Err(EncodeError::InvalidUnit(248))
        );
        let write = Request::WriteMultipleRegisters {
            address: 0,
            values: (0..124).collect(),
        };
        assert!(matches!(
            encode_request(1, &write),
            Err(EncodeError::RegisterCount {
                count: 124,
                max: 123,
                ..
            })
        ));
        let overflow = Request::ReadInputRegisters {
            address: 0xFFFF,
            count: 2,
        };
        assert!(matches!(
            encode_request(1, &overflow),
            Err(EncodeError::AddressOverflow { .. })
        ));
        assert_eq!(
            encode_response(
                0,
                &Response::WriteSingleRegister {
                    address: 0,
                    value: 0
                }
            ),
            Err(EncodeError::InvalidUnit(0))
        );
        let empty = Response::ReadInputRegisters {
            values: Registers::new(),
        };
        assert!(encode_response(1, &empty).is_err());
    }

    fn raw_frame(body: &[u8]) -> Vec<u8> {
        let mut v = body.to_vec();
        v.extend_from_slice(&crc16_modbus(body).to_le_bytes());
        v
    }

    #[test]
    fn decoder_flags_invalid_requests_with_the_exception_to_answer() {
        let cases: [(&[u8], ExceptionCode); 4] = [
            (&[1, 3, 0, 0, 0, 126], ExceptionCode::IllegalDataValue),
            (&[1, 4, 0xFF, 0xFF, 0, 2], ExceptionCode::IllegalDataAddress),
            (
                &[1, 0x10, 0, 0, 0, 2, 3, 0, 0, 0],
                ExceptionCode::IllegalDataValue,
            ),
            (&[0, 3, 0, 0, 0, 1], ExceptionCode::IllegalFunction),
        ];
        for (body, want) in cases {
            let mut d = RequestDecoder::new(BAUD);
            d.push(&raw_frame(body), 0);
            match d.next_request(0) {
                Some(Err(DecodeError::InvalidRequest { exception, .. })) => {
                    assert_eq!(exception, want, "{body:?}")
                }
                other => panic!("{body:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn unknown_function_is_finished_by_the_silence() {
        // 0x2B (encapsulated interface) has no length rule here.
        let frame = raw_frame(&[9, 0x2B, 0x0E, 0x01, 0x00]);
        let mut d = RequestDecoder::new(BAUD);
        d.push(&frame, 0);
        assert_eq!(d.next_request(1_000_000), None, "still within t3.5");
        assert_eq!(
            d.next_request(2_000_000),
            Some(Err(DecodeError::UnsupportedFunction {
                unit: 9,
                function: 0x2B
            }))
        );
        assert_eq!(d.buffered(), 0);
    }

    #[test]
    fn a_frame_cut_by_a_silence_is_dropped_and_the_next_decodes() {
        let good = encode_request(
            9,
            &Request::ReadInputRegisters {
                address: 2000,
                count: 3,
            },
        )
        .unwrap();
        let mut d = RequestDecoder::new(BAUD);
        d.push(&good.as_bytes()[..5], 0);
        assert_eq!(d.next_request(100_000), None);
        // The rest arrives after a silence: the first part was a truncated frame.
        d.push(&good.as_bytes()[5..], 3_000_000);
        d.push(good.as_bytes(), 3_000_000);
        let got = drain_requests(&mut d, 3_000_000);
        assert_eq!(got[0], Err(DecodeError::Truncated { bytes: 5 }));
        assert!(got[1..].iter().any(|r| r.is_ok()), "{got:?}");
        assert_eq!(d.stats().truncated, 1);
    }

    #[test]
    fn garbage_and_bad_crc_are_skipped_and_counted() {
        let good = |v| {
            encode_response(
                9,
                &Response::ReadInputRegisters {
                    values: regs(&[v, 2, 3]),
                },
            )
            .unwrap()
        };
        let mut bytes = vec![0xFF, 0x00, 0x09, 0x04, 0xFE, 0x11];
        let garbage = bytes.len() as u64;
        bytes.extend_from_slice(good(1).as_bytes());
        let mut corrupt = good(2);
        let last = corrupt.len() - 1;
        corrupt.as_bytes_mut()[last] ^= 0x5A;
        bytes.extend_from_slice(corrupt.as_bytes());
        bytes.extend_from_slice(good(3).as_bytes());
        let (d, got) = feed_responses(&bytes, 0);
        let firsts: Vec<u16> = got
            .iter()
            .filter_map(|r| match r {
                Ok(ResponseFrame {
                    response: Response::ReadInputRegisters { values },
                    ..
                }) => Some(values[0]),
                _ => None,
            })
            .collect();
        assert_eq!(firsts, vec![1, 3]);
        assert_eq!(d.stats().bad_crc, 1);
        assert!(d.stats().garbage_bytes > garbage);
    }

    #[test]
    fn a_frame_inside_a_frame_still_arriving_is_not_taken_out_of_it() {
        // A write whose register values spell a complete, valid read request.
        let inner = encode_request(
            9,
            &Request::ReadInputRegisters {
                address: 2000,
                count: 3,
            },
        )
        .unwrap();
        let b = inner.as_bytes();
        let values: Registers = b
            .chunks(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect();
        let outer = RequestFrame {
            unit: 9,
            request: Request::WriteMultipleRegisters {
                address: 1000,
                values,
            },
        };
        let adu = encode_request(9, &outer.request).unwrap();
        let (head, tail) = adu.as_bytes().split_at(adu.len() - 2);
        let mut d = RequestDecoder::new(BAUD);
        d.push(head, 0);
        assert_eq!(d.next_request(500_000), None);
        d.push(tail, 600_000);
        assert_eq!(d.next_request(600_000), Some(Ok(outer)));
        assert_eq!(d.next_request(600_000), None);
        assert_eq!(d.stats().garbage_bytes, 0);
    }

    #[test]
    fn garbage_claiming_a_long_frame_costs_one_silence_not_the_frame_behind_it() {
        let good = encode_response(
            9,
            &Response::WriteMultipleRegisters {
                address: 1000,
                count: 3,
            },
        )
        .unwrap();
        // Unit 9, read response, 240 bytes claimed: waits for them or a silence.
        let mut bytes = vec![0x09, 0x03, 0xF0];
        bytes.extend_from_slice(good.as_bytes());
        let mut d = ResponseDecoder::new(BAUD);
        d.push(&bytes, 0);
        assert_eq!(d.next_response(1_000_000), None);
        let got = drain_responses(&mut d, 1_750_000);
        assert_eq!(got.len(), 1, "{got:?}");
        assert_eq!(
            got[0].as_ref().unwrap().response,
            Response::WriteMultipleRegisters {
                address: 1000,
                count: 3
            }
        );
        assert_eq!(d.stats().garbage_bytes, 3);
        assert_eq!(d.buffered(), 0);
    }

    proptest! {
        #[test]
        fn request_decoder_never_panics(
            chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..80), 0..12),
            gaps in proptest::collection::vec(0u64..5_000_000, 12),
        ) {
            let mut d = RequestDecoder::new(BAUD);
            let mut now = 0;
            for (c, gap) in chunks.iter().zip(&gaps) {
                now += gap;
                let mut rest = &c[..];
                while !rest.is_empty() {
                    let n = d.push(rest, now);
                    rest = &rest[n..];
                    drain_requests(&mut d, now);
                }
            }
            drain_requests(&mut d, now + 10_000_000);
            prop_assert_eq!(d.buffered(), 0);
        }

        #[test]
        fn response_decoder_never_panics_and_recovers(
            noise in proptest::collection::vec(any::<u8>(), 0..400),
            v in any::<u16>(),
        ) {
            let frame = encode_response(9, &Response::ReadInputRegisters { values: regs(&[v, 1, 2]) }).unwrap();
            // Noise then, after a silence, a good frame: it must decode.
            let (mut d, _) = feed_responses(&noise, 0);
            drain_responses(&mut d, 5_000_000);
            d.push(frame.as_bytes(), 5_000_000);
            let got = drain_responses(&mut d, 5_000_000);
            prop_assert!(got.iter().any(|r| matches!(r, Ok(f) if f.response == Response::ReadInputRegisters { values: regs(&[v, 1, 2]) })), "{:?}", got);
        }

        #[test]
        fn response_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..260)) {
            let _ = parse_response(&bytes);
            let _ = parse_request(&bytes);
        }

        #[test]
        fn encoded_writes_round_trip(unit in 0u8..=247, address in 0u16..0xFF00, values in proptest::collection::vec(any::<u16>(), 1..=123)) {
            let request = Request::WriteMultipleRegisters { address, values: Registers::from_slice(&values).unwrap() };
            let adu = encode_request(unit, &request).unwrap();
            let mut d = RequestDecoder::new(BAUD);
            d.push(adu.as_bytes(), 0);
            prop_assert_eq!(d.next_request(0), Some(Ok(RequestFrame { unit, request })));
        }
    }
}
