//! perception: marks — object descriptions, the QR payload, the printable mark generator,
//! the calibrated camera model, and reading a mark's 6-D pose and payload from one image.
//!
//! Frames: `camera` (x right, y down, z forward), `mark` (origin at the centre of the
//! magenta square, x right and y up on the upright print, z out of the printed face),
//! `object`. `camera_from_mark` maps mark coordinates into the camera frame. SI units inside.

pub mod camera;
pub mod cli;
pub mod description;
pub mod detect;
pub mod geometry;
pub mod mark;
pub mod payload;
pub mod pose;
pub mod qr;
pub mod reader;
pub mod reliability;
pub mod service;

pub use camera::Camera;
pub use description::ObjectDescription;
pub use geometry::Pose;
pub use mark::MarkDesign;
pub use payload::MarkPayload;
pub use reader::{FrameResult, MarkObservation, MarkReader, ReaderConfig, RejectReason, Rejection};

/// The camera calibrations shipped with the project (perception/cameras/*.toml).
pub mod cameras {
    /// The virtual cell's hand camera.
    pub const HAND_CAMERA: &str = include_str!("../cameras/hand_camera.toml");
}

/// The object descriptions shipped with the project (perception/objects/*.toml).
pub mod objects {
    pub const BOTTLE_500ML: &str = include_str!("../objects/bottle_500ml.toml");
    pub const JUICE_250ML: &str = include_str!("../objects/juice_250ml.toml");
    pub const FLASHLIGHT: &str = include_str!("../objects/flashlight.toml");
    pub const TABLE: &str = include_str!("../objects/table.toml");
    /// All of them, with their file names.
    pub const ALL: [(&str, &str); 4] = [
        ("bottle_500ml.toml", BOTTLE_500ML),
        ("juice_250ml.toml", JUICE_250ML),
        ("flashlight.toml", FLASHLIGHT),
        ("table.toml", TABLE),
    ];
}
