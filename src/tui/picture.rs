//! Pixels for the terminal: boxes, rings and crosses drawn onto small
//! images, the fit of an image into a block of cells, and the true-colour half-block widget
//! (one cell = two pixels: the upper one as the foreground of `▀`, the lower as background)
//! that works in every terminal, over SSH too. Pure functions: no terminal IO.

use image::{Rgb, RgbImage};
use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Color;
use ratatui::widgets::Widget;

use crate::data::draw::store_class_color;

pub fn class_color_term(class_id: i64) -> Color {
    let [r, g, b] = store_class_color(class_id);
    Color::Rgb(r, g, b)
}

/// The pixel size of an image of `w × h` shown in `cols × rows` cells with half blocks
/// (`cols` pixels across, `2·rows` down), keeping its aspect.
pub fn fit(cols: u16, rows: u16, w: u32, h: u32) -> (u32, u32) {
    if cols == 0 || rows == 0 || w == 0 || h == 0 {
        return (0, 0);
    }
    let (aw, ah) = (cols as f64, rows as f64 * 2.0);
    let s = (aw / w as f64).min(ah / h as f64);
    let pw = ((w as f64 * s).floor() as u32).clamp(1, cols as u32);
    let ph = ((h as f64 * s).floor() as u32).clamp(1, rows as u32 * 2);
    (pw, ph)
}

/// Where an image of `pw × ph` pixels lies in `area` with half blocks: centred.
pub fn placement(area: Rect, pw: u32, ph: u32) -> Rect {
    let cw = (pw as u16).min(area.width);
    let ch = (ph.div_ceil(2) as u16).min(area.height);
    Rect::new(
        area.x + (area.width - cw) / 2,
        area.y + (area.height - ch) / 2,
        cw,
        ch,
    )
}

/// `img` scaled to `w × h` (a triangle filter: cheap at terminal sizes).
pub fn scaled(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    if img.dimensions() == (w, h) {
        return img.clone();
    }
    image::imageops::resize(
        img,
        w.max(1),
        h.max(1),
        image::imageops::FilterType::Triangle,
    )
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

/// A cross with arms of `arm` pixels, dark-outlined so that it reads on any table.
pub fn cross(img: &mut RgbImage, x: f64, y: f64, arm: i64, color: [u8; 3]) {
    if !(x.is_finite() && y.is_finite()) {
        return;
    }
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for d in -arm..=arm {
        put(img, cx + d, cy, color);
        put(img, cx, cy + d, color);
    }
}

/// A ring of radius `r`.
pub fn ring(img: &mut RgbImage, x: f64, y: f64, r: f64, color: [u8; 3]) {
    if !(x.is_finite() && y.is_finite() && r.is_finite()) || r <= 0.0 {
        return;
    }
    let steps = ((r * 8.0).ceil() as usize).clamp(16, 4096);
    for k in 0..steps {
        let t = k as f64 / steps as f64 * std::f64::consts::TAU;
        put(
            img,
            (x + r * t.cos()).round() as i64,
            (y + r * t.sin()).round() as i64,
            color,
        );
    }
}

/// A rectangle's outline.
pub fn rect(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    for i in x..x + w.max(1) {
        put(img, i, y, color);
        put(img, i, y + h.max(1) - 1, color);
    }
    for j in y..y + h.max(1) {
        put(img, x, j, color);
        put(img, x + w.max(1) - 1, j, color);
    }
}

/// Draws an image with true-colour half blocks, centred in the area (see [`placement`]).
/// The image should already have the size [`fit`] gives for the area.
pub struct HalfBlocks<'a>(pub &'a RgbImage);

impl Widget for HalfBlocks<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let img = self.0;
        let (pw, ph) = img.dimensions();
        if pw == 0 || ph == 0 || area.is_empty() {
            return;
        }
        let at = placement(area, pw, ph);
        for cy in 0..at.height {
            for cx in 0..at.width {
                let x = cx as u32;
                let (yt, yb) = (cy as u32 * 2, cy as u32 * 2 + 1);
                if x >= pw || yt >= ph {
                    continue;
                }
                let t = img.get_pixel(x, yt).0;
                let cell = &mut buf[(at.x + cx, at.y + cy)];
                cell.set_char('▀').set_fg(Color::Rgb(t[0], t[1], t[2]));
                if yb < ph {
                    let b = img.get_pixel(x, yb).0;
                    cell.set_bg(Color::Rgb(b[0], b[1], b[2]));
                } else {
                    cell.set_bg(Color::Reset);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_keeps_the_aspect_inside_the_cells() {
        // 4:3 into 50x20 cells = 50x40 pixels: height bound.
        assert_eq!(fit(50, 20, 320, 240), (50, 37));
        assert_eq!(fit(0, 20, 320, 240), (0, 0));
        let (w, h) = fit(200, 60, 320, 240);
        assert!(w <= 200 && h <= 120);
        assert!((w as f64 / h as f64 - 4.0 / 3.0).abs() < 0.05);
    }

    #[test]
    fn half_blocks_put_two_pixels_in_a_cell() {
        let mut img = RgbImage::from_pixel(2, 2, Rgb([10, 20, 30]));
        img.put_pixel(0, 1, Rgb([1, 2, 3]));
        let mut buf = Buffer::empty(Rect::new(0, 0, 2, 1));
        HalfBlocks(&img).render(buf.area, &mut buf);
        let c = &buf[(0, 0)];
        assert_eq!(c.symbol(), "▀");
        assert_eq!(c.fg, Color::Rgb(10, 20, 30));
        assert_eq!(c.bg, Color::Rgb(1, 2, 3));
    }
}
