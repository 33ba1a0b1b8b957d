//! Where things are on the screen, in cells: the body between the bars, the picture's
//! block beside the side panel, the labels screen's picture. Both drawing ([`super::ui`])
//! and `App::update` (mouse clicks on the picture) read it, so they agree.

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::widgets::Block;

const SIDE: u16 = 30;

/// The body of the screen, below the top bar and above the status and help lines.
pub fn body_area(full: Rect) -> Rect {
    let [_, body, _, _] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Min(0),
        Constraint::Length(1),
        Constraint::Length(1),
    ])
    .areas(full);
    body
}

/// The split of an image screen: the picture's bordered block and the side panel.
pub fn image_split(body: Rect) -> (Rect, Rect) {
    let side = if body.width >= 60 {
        SIDE
    } else {
        body.width / 3
    };
    let [img, side] =
        Layout::horizontal([Constraint::Min(10), Constraint::Length(side)]).areas(body);
    (img, side)
}

/// The cells the labels screen draws its frame in (inside the border): clicks map through
/// it, so `update` and `draw` agree.
pub fn labels_image_area(full: Rect) -> Rect {
    let (img, _) = image_split(body_area(full));
    Block::bordered().inner(img)
}
