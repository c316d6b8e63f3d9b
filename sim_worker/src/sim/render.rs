//! Rendering a 2-D pen path as a small grayscale image: an anti-aliased
//! polyline of a given pen width, the pixel intensity falling linearly from 1
//! to 0 over the last pixel of the pen's half-width.

use serde_json::{json, Value};

/// A grayscale image: `side × side` intensities in [0, 1], row-major, row 0 at
/// the top.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Rows and columns.
    pub side: usize,
    /// Intensities, rounded to 3 decimals (finer than an 8-bit image; short JSON).
    pub pixels: Vec<f64>,
}

impl Image {
    /// The image as the server's `Image` JSON object.
    pub fn to_json(&self) -> Value {
        json!({"height": self.side, "width": self.side, "channels": 1, "pixels": self.pixels})
    }
}

/// Where a path is drawn: the square `[lower, lower + extent]²` of the plane
/// maps onto the image, `shift` (pixels, x then y) moves the drawing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Corner of the square (x, y), bottom left.
    pub lower: [f64; 2],
    /// Side of the square in plane units.
    pub extent: f64,
    /// Pixels per side.
    pub side: usize,
    /// Translation of the drawing in pixels (x right, y down).
    pub shift: [f64; 2],
}

impl Frame {
    /// Pixel coordinates (column, row) of a plane point.
    fn pixel_of(self, p: &[f64]) -> [f64; 2] {
        let scale = self.side as f64 / self.extent;
        [
            (p[0] - self.lower[0]) * scale + self.shift[0],
            (self.lower[1] + self.extent - p[1]) * scale + self.shift[1],
        ]
    }
}

/// Distance from `p` to the segment `a`–`b`.
fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let length2 = dx * dx + dy * dy;
    let t = if length2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / length2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p[0] - a[0] - t * dx).powi(2) + (p[1] - a[1] - t * dy).powi(2)).sqrt()
}

/// Draws `path` (rows of at least 2 coordinates: x, y) in `frame` with a pen
/// `pen_width` pixels wide.
pub fn draw_path(path: &[Vec<f64>], frame: Frame, pen_width: f64) -> Image {
    let points: Vec<[f64; 2]> = path.iter().map(|p| frame.pixel_of(p)).collect();
    let segments: Vec<([f64; 2], [f64; 2])> = match points.len() {
        1 => vec![(points[0], points[0])],
        _ => points.windows(2).map(|w| (w[0], w[1])).collect(),
    };
    let half = 0.5 * pen_width;
    let side = frame.side;
    let mut pixels = vec![0.0; side * side];
    for row in 0..side {
        for col in 0..side {
            let centre = [col as f64 + 0.5, row as f64 + 0.5];
            let d = segments
                .iter()
                .map(|(a, b)| segment_distance(centre, *a, *b))
                .fold(f64::INFINITY, f64::min);
            let intensity = (half + 0.5 - d).clamp(0.0, 1.0);
            pixels[row * side + col] = (intensity * 1000.0).round() / 1000.0;
        }
    }
    Image { side, pixels }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(shift: [f64; 2]) -> Frame {
        Frame {
            lower: [0.0, 0.0],
            extent: 1.0,
            side: 16,
            shift,
        }
    }

    #[test]
    fn a_horizontal_line_lights_its_row_only() {
        let path = vec![vec![0.1, 0.5], vec![0.9, 0.5]];
        let img = draw_path(&path, frame([0.0, 0.0]), 1.0);
        // y = 0.5 is the boundary between rows 7 and 8 (pixel y = 8.0).
        let row = |r: usize| img.pixels[r * 16..(r + 1) * 16].iter().sum::<f64>();
        assert!(row(7) > 5.0 && row(8) > 5.0, "{} {}", row(7), row(8));
        assert_eq!(row(2), 0.0);
        assert_eq!(row(13), 0.0);
        assert!(img.pixels.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn width_thickens_and_shift_moves_the_stroke() {
        let path = vec![vec![0.5, 0.1], vec![0.5, 0.9]];
        let ink = |img: &Image| img.pixels.iter().sum::<f64>();
        let thin = draw_path(&path, frame([0.0, 0.0]), 1.0);
        let thick = draw_path(&path, frame([0.0, 0.0]), 3.0);
        assert!(ink(&thick) > 2.0 * ink(&thin));
        let moved = draw_path(&path, frame([3.0, 0.0]), 1.0);
        let column_ink =
            |img: &Image, c: usize| (0..16).map(|r| img.pixels[r * 16 + c]).sum::<f64>();
        assert!(column_ink(&moved, 11) > 5.0 && column_ink(&thin, 11) == 0.0);
        assert_eq!(moved.to_json()["pixels"].as_array().unwrap().len(), 256);
    }
}
