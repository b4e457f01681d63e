//! Device protocols: documented byte layouts, encoders and validating decoders.
//!
//! | protocol | transport | module |
//! | --- | --- | --- |
//! | fingertip proximity sensor node | CAN | [`proximity_can`] |
//! | the same sensor on a serial line | serial | [`proximity_serial`] |
//! | the arm's external streaming interface | CAN | [`arm_can`] |
//! | the parallel-jaw gripper (Modbus RTU, 2F-85-like register map) | serial | [`gripper`] over [`modbus_rtu`] |
//!
//! Decoders never panic and never allocate; a frame that is not for them yields `Ok(None)`,
//! a frame that is for them but wrong yields an error saying what is wrong.

pub mod arm_can;
pub mod crc;
pub mod gripper;
pub mod modbus_rtu;
pub mod pack;
pub mod proximity;
pub mod proximity_can;
pub mod proximity_serial;
