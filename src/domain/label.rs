//! A label is a circle: a class and its pickup point, with the radius of the paper's
//! approximate segmentation.

use serde::{Deserialize, Serialize};

use super::ClassId;

/// Network input width (the paper's 256x192, W x H).
pub const NET_WIDTH: u32 = 256;
/// Network input height.
pub const NET_HEIGHT: u32 = 192;
/// Circle radius at 256x192, as in the original code (`dist < 15`).
pub const DEFAULT_RADIUS_AT_NET: f32 = 15.0;

/// A circular label in the pixel coordinates of the image it belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    pub class: ClassId,
    /// Pickup point, x in pixels (column), sub-pixel.
    pub x: f32,
    /// Pickup point, y in pixels (row), sub-pixel.
    pub y: f32,
    pub radius: f32,
}

impl Circle {
    /// The default radius for an image of the given width: 15 px at 256 wide, scaled.
    pub fn default_radius(image_width: u32) -> f32 {
        DEFAULT_RADIUS_AT_NET * image_width as f32 / NET_WIDTH as f32
    }

    /// This circle in an image scaled by (sx, sy); the radius follows the x scale, since
    /// every supported size keeps the 4:3 aspect closely enough for a circle to stay one.
    pub fn scaled(&self, sx: f32, sy: f32) -> Circle {
        Circle {
            class: self.class,
            x: self.x * sx,
            y: self.y * sy,
            radius: self.radius * (sx + sy) * 0.5,
        }
    }

    /// Strictly inside, as the original code's `dist < 15`. Pixel centres are at integer
    /// coordinates, matching how the authors' labels were clicked.
    pub fn contains(&self, px: f32, py: f32) -> bool {
        let dx = px - self.x;
        let dy = py - self.y;
        dx * dx + dy * dy < self.radius * self.radius
    }
}
