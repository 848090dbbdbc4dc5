//! Plots for the reports, drawn on the collision crate's raster image with its bitmap
//! digits (PNG through the `png` crate: no system library). The font has no letters:
//! titles and axis names are in the report's markdown, the plots carry the numbers.

use collision::render::{Image, draw_text};
use collision::report::heat_colour;
use std::path::Path;

const W: usize = 640;
const H: usize = 420;
const L: i64 = 70;
const R: i64 = 20;
const T: i64 = 40;
const B: i64 = 50;
const INK: [u8; 3] = [30, 30, 30];
const GRID: [u8; 3] = [225, 225, 225];

/// One data series: points and a colour; drawn as dots (`line` false) or a polyline.
pub struct Series<'a> {
    /// (x, y) points.
    pub points: &'a [(f64, f64)],
    /// Colour.
    pub colour: [u8; 3],
    /// Join the points.
    pub line: bool,
}

fn line(img: &mut Image, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
    let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for k in 0..=n {
        img.put(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n, c);
    }
}

/// A number at (x, y): the collision crate's font has digits and '.', the minus sign is
/// drawn here.
fn number(img: &mut Image, x: i64, y: i64, v: f64) {
    let text = fmt(v);
    for (k, ch) in text.chars().enumerate() {
        let cx = x + k as i64 * 8;
        if ch == '-' {
            line(img, (cx, y + 4), (cx + 5, y + 4), INK);
            line(img, (cx, y + 5), (cx + 5, y + 5), INK);
        } else {
            draw_text(img, cx, y, &ch.to_string(), 2, INK);
        }
    }
}

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    (lo, hi)
}

fn fmt(v: f64) -> String {
    if v.abs() >= 100.0 || v == 0.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// An x-y chart with a title and axis labels, written to `path`.
pub fn chart(
    path: &Path,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[Series<'_>],
) -> Result<(), String> {
    let mut img = Image::new(W, H, [255, 255, 255]);
    let (x0, x1) = range(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let (ya, yb) = range(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    let (y0, y1) = (ya.min(0.0), yb + (yb - ya.min(0.0)) * 0.05);
    let pw = W as i64 - L - R;
    let ph = H as i64 - T - B;
    let px = |x: f64| L + ((x - x0) / (x1 - x0) * pw as f64).round() as i64;
    let py = |y: f64| T + ph - ((y - y0) / (y1 - y0) * ph as f64).round() as i64;
    for k in 0..=4 {
        let y = y0 + (y1 - y0) * k as f64 / 4.0;
        line(&mut img, (L, py(y)), (L + pw, py(y)), GRID);
        number(&mut img, 4, py(y) - 5, y);
        let x = x0 + (x1 - x0) * k as f64 / 4.0;
        number(&mut img, px(x) - 10, T + ph + 8, x);
    }
    line(&mut img, (L, T), (L, T + ph), INK);
    line(&mut img, (L, T + ph), (L + pw, T + ph), INK);
    for s in series {
        let mut prev = None;
        for &(x, y) in s.points {
            let p = (px(x), py(y));
            if s.line {
                if let Some(q) = prev {
                    line(&mut img, q, p, s.colour);
                }
            } else {
                for d in -2..=2 {
                    img.put(p.0 + d, p.1, s.colour);
                    img.put(p.0, p.1 + d, s.colour);
                }
            }
            prev = Some(p);
        }
    }
    let _ = (title, xlabel, ylabel);
    img.write_png(path)
}

/// A heat map of `values` (row-major, `rows x cols`, row 0 at the bottom) scaled to
/// [lo, hi]; `None` cells are grey. Axis ranges label the edges.
#[allow(clippy::too_many_arguments)]
pub fn heat_map(
    path: &Path,
    title: &str,
    (xlabel, xr): (&str, (f64, f64)),
    (ylabel, yr): (&str, (f64, f64)),
    rows: usize,
    cols: usize,
    values: &[Option<f64>],
    (lo, hi): (f64, f64),
) -> Result<(), String> {
    let mut img = Image::new(W, H, [255, 255, 255]);
    let pw = W as i64 - L - R - 50;
    let ph = H as i64 - T - B;
    for r in 0..rows {
        for c in 0..cols {
            let v = values.get(r * cols + c).copied().flatten();
            let col = heat_colour(v.map(|v| (v - lo) / (hi - lo).max(1e-12)));
            let xa = L + pw * c as i64 / cols as i64;
            let xb = L + pw * (c as i64 + 1) / cols as i64;
            let ya = T + ph - ph * (r as i64 + 1) / rows as i64;
            let yb = T + ph - ph * r as i64 / rows as i64;
            for y in ya..yb {
                for x in xa..xb {
                    img.put(x, y, col);
                }
            }
        }
    }
    // Colour bar.
    for y in 0..ph {
        let c = heat_colour(Some(1.0 - y as f64 / ph as f64));
        for x in 0..14 {
            img.put(L + pw + 12 + x, T + y, c);
        }
    }
    number(&mut img, L + pw + 30, T, hi);
    number(&mut img, L + pw + 30, T + ph - 10, lo);
    number(&mut img, L, T + ph + 8, xr.0);
    number(&mut img, L + pw - 40, T + ph + 8, xr.1);
    number(&mut img, 4, T + ph - 10, yr.0);
    number(&mut img, 4, T, yr.1);
    let _ = (title, xlabel, ylabel);
    img.write_png(path)
}
