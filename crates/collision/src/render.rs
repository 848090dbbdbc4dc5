//! A small software rasteriser for the heat-map images: orthographic projection,
//! z-buffer, per-vertex colours interpolated over each triangle, Lambert shading toward
//! the viewer, a colour bar with labels drawn in a 3x5 pixel font, PNG output.

use crate::math::Vector3;
use crate::mesh::TriMesh;

/// Which way the camera looks at the phantom.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    /// From the front (anterior, looking along +y): image right = +x (the patient's
    /// left), up = +z (head).
    Front,
    /// From the patient's left (looking along -x): image right = +y (posterior), up = +z.
    Side,
}

/// An RGB image.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// Row-major RGB bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A filled image.
    pub fn new(width: usize, height: usize, bg: [u8; 3]) -> Self {
        Self {
            width,
            height,
            rgb: bg
                .iter()
                .copied()
                .cycle()
                .take(width * height * 3)
                .collect(),
        }
    }

    /// Sets a pixel (ignored outside).
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Reads a pixel.
    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Encodes as PNG.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), String> {
        let f = std::fs::File::create(path).map_err(|e| e.to_string())?;
        let mut enc = png::Encoder::new(
            std::io::BufWriter::new(f),
            self.width as u32,
            self.height as u32,
        );
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| e.to_string())?;
        w.write_image_data(&self.rgb).map_err(|e| e.to_string())?;
        w.finish().map_err(|e| e.to_string())
    }
}

/// 3x5 glyphs for digits, '.', '%' and a few letters (bit 2 = left column).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '/' => [1, 1, 2, 4, 4],
        'd' => [1, 1, 7, 5, 7],
        'i' => [2, 0, 2, 2, 2],
        'r' => [0, 6, 5, 4, 4],
        's' => [0, 7, 6, 1, 7],
        'F' => [7, 4, 6, 4, 4],
        'S' => [7, 4, 7, 1, 7],
        _ => [0; 5],
    }
}

/// Draws text at (x, y) with `scale` pixels per font pixel.
pub fn draw_text(img: &mut Image, x: i64, y: i64, text: &str, scale: i64, c: [u8; 3]) {
    for (k, ch) in text.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            img.put(
                                x + (k as i64 * 4 + col) * scale + dx,
                                y + row as i64 * scale + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// The colour bar beside a heat map.
#[derive(Clone, Copy, Debug)]
pub struct Legend {
    /// The value at the top of the bar (the bottom is 1; 0 is the grey swatch).
    pub max_value: u32,
    /// The number of possible values, printed as `dirs/{bins}`.
    pub bins: usize,
    /// Colour of a share in [0, 1] of the bar; `None` is the swatch of 0.
    pub palette: fn(Option<f64>) -> [u8; 3],
}

/// Renders the mesh with per-vertex colours from `view`, with the colour bar of
/// `legend`. 800 px tall.
pub fn render_heatmap(mesh: &TriMesh, colours: &[[u8; 3]], view: View, legend: &Legend) -> Image {
    let Legend {
        max_value,
        bins,
        palette,
    } = *legend;
    let (lo, hi) = mesh.bbox();
    let proj = |p: &Vector3| -> (f64, f64, f64) {
        match view {
            View::Front => (p.x, p.z, -p.y),
            View::Side => (p.y, p.z, p.x),
        }
    };
    let (u0, u1) = match view {
        View::Front => (lo.x, hi.x),
        View::Side => (lo.y, hi.y),
    };
    let (v0, v1) = (lo.z, hi.z);
    let height = 800usize;
    let margin = 40.0;
    let scale = (height as f64 - 2.0 * margin) / (v1 - v0).max(1e-6);
    let plot_w = ((u1 - u0) * scale + 2.0 * margin).ceil() as usize;
    let bar_w = 140usize;
    let width = plot_w + bar_w;
    let mut img = Image::new(width, height, [255, 255, 255]);
    let mut zbuf = vec![f64::NEG_INFINITY; width * height];
    let view_dir = match view {
        View::Front => Vector3::new(0.0, -1.0, 0.0),
        View::Side => Vector3::new(1.0, 0.0, 0.0),
    };
    for t in 0..mesh.len() {
        let [a, b, c] = mesh.corners(t);
        let n = (b - a).cross(&(c - a));
        let nl = n.norm();
        if nl == 0.0 {
            continue;
        }
        let shade = 0.35 + 0.65 * (n.dot(&view_dir) / nl).abs();
        let tri = mesh.triangles[t];
        let pts: Vec<(f64, f64, f64)> = [a, b, c]
            .iter()
            .map(|p| {
                let (u, v, d) = proj(p);
                (
                    margin + (u - u0) * scale,
                    height as f64 - margin - (v - v0) * scale,
                    d,
                )
            })
            .collect();
        // The pixel range of the triangle along one image axis, clipped to `0..size`.
        let range = |coord: fn(&(f64, f64, f64)) -> f64, size: usize| {
            let lo = pts.iter().map(coord).fold(f64::INFINITY, f64::min);
            let hi = pts.iter().map(coord).fold(f64::NEG_INFINITY, f64::max);
            (
                lo.floor().max(0.0) as usize,
                hi.ceil().min(size as f64 - 1.0) as usize,
            )
        };
        let (minx, maxx) = range(|p| p.0, width);
        let (miny, maxy) = range(|p| p.1, height);
        let area = (pts[1].0 - pts[0].0) * (pts[2].1 - pts[0].1)
            - (pts[2].0 - pts[0].0) * (pts[1].1 - pts[0].1);
        if area.abs() < 1e-12 {
            continue;
        }
        for y in miny..=maxy {
            for x in minx..=maxx {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let w0 =
                    ((pts[1].0 - px) * (pts[2].1 - py) - (pts[2].0 - px) * (pts[1].1 - py)) / area;
                let w1 =
                    ((pts[2].0 - px) * (pts[0].1 - py) - (pts[0].0 - px) * (pts[2].1 - py)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let depth = w0 * pts[0].2 + w1 * pts[1].2 + w2 * pts[2].2;
                let zi = y * width + x;
                if depth <= zbuf[zi] {
                    continue;
                }
                zbuf[zi] = depth;
                let col: [u8; 3] = core::array::from_fn(|k| {
                    let v = w0 * colours[tri[0] as usize][k] as f64
                        + w1 * colours[tri[1] as usize][k] as f64
                        + w2 * colours[tri[2] as usize][k] as f64;
                    (v * shade).round().clamp(0.0, 255.0) as u8
                });
                img.put(x as i64, y as i64, col);
            }
        }
    }
    // Colour bar.
    let bx = plot_w as i64 + 20;
    let (by0, by1) = (margin as i64 + 30, height as i64 - margin as i64);
    for y in by0..=by1 {
        let s = (by1 - y) as f64 / (by1 - by0) as f64;
        let c = palette(Some(s));
        for x in bx..bx + 30 {
            img.put(x, y, c);
        }
    }
    let black = [0, 0, 0];
    draw_text(&mut img, bx + 36, by1 - 10, "1", 3, black);
    draw_text(
        &mut img,
        bx + 36,
        (by0 + by1) / 2 - 7,
        &format!("{}", max_value.div_ceil(2).max(1)),
        3,
        black,
    );
    draw_text(&mut img, bx + 36, by0, &format!("{max_value}"), 3, black);
    draw_text(
        &mut img,
        bx - 4,
        by0 - 26,
        &format!("dirs/{bins}"),
        3,
        black,
    );
    // Grey swatch = unreachable.
    for y in by1 + 8..by1 + 20 {
        for x in bx..bx + 30 {
            img.put(x, y, palette(None));
        }
    }
    draw_text(&mut img, bx + 36, by1 + 6, "0", 3, black);
    draw_text(
        &mut img,
        10,
        10,
        if view == View::Front { "F" } else { "S" },
        4,
        black,
    );
    img
}
