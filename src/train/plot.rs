//! Learning-curve plots as PNG, drawn by hand on the png crate (no font or plotting dependency).
//!
//! [`write_png`] stacks one or more [`Panel`]s vertically over a shared x axis and writes an
//! RGB8 PNG; [`render`] returns the same pixels without encoding them. Each panel has a black
//! axes box, light grey grid lines at 1-2-5 tick values, numeric tick labels, its title at the
//! top left inside the box and a legend (colour swatch and label) inside the box where it hides
//! the least of the data. Text uses an embedded 5x7 bitmap font (lowercase is drawn with
//! the uppercase glyphs; characters it lacks are drawn as `?`).
//!
//! Any input is accepted: non-finite points leave a gap in their line, values outside the
//! panel's y range are clipped to the plot area, empty panels, empty series, single points and
//! a zero-width x range are drawn without panicking, and every coordinate is clamped before it
//! is cast to an integer.

use std::fs::File;
use std::io::{self, BufWriter};
use std::path::Path;

/// One line of the plot.
pub struct Series<'a> {
    /// Legend text; a series with an empty label is left out of the legend.
    pub label: &'a str,
    /// Line colour.
    pub rgb: [u8; 3],
    /// `(x, y)` points in drawing order; a point with a non-finite coordinate breaks the line.
    pub points: &'a [(f64, f64)],
}

/// A panel: y from y_min to y_max, its series, a y-axis title.
///
/// A non-finite `y_min` or `y_max` is taken from the finite data of the panel (with 5 %
/// headroom); bounds given in the wrong order are swapped, and equal bounds are padded.
pub struct Panel<'a> {
    /// Drawn at the top left inside the panel.
    pub title: &'a str,
    /// Value at the bottom edge of the plot area.
    pub y_min: f64,
    /// Value at the top edge of the plot area.
    pub y_max: f64,
    /// The lines, drawn in order (later ones on top).
    pub series: Vec<Series<'a>>,
}

/// Draws the panels stacked vertically, sharing the x axis (x_title, range from the data, min 0), as an RGB PNG of `width`×`height` pixels at `path`.
///
/// A zero `width` or `height` is refused with [`io::ErrorKind::InvalidInput`] (PNG has no
/// empty images).
pub fn write_png(
    path: &Path,
    x_title: &str,
    panels: &[Panel<'_>],
    width: u32,
    height: u32,
) -> io::Result<()> {
    if width == 0 || height == 0 {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("plot size {width}x{height}: a PNG needs at least one pixel"),
        ));
    }
    let pixels = render(x_title, panels, width, height);
    let file = BufWriter::new(File::create(path)?);
    let mut encoder = png::Encoder::new(file, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&pixels)?;
    writer.finish()?;
    Ok(())
}

/// The RGB8 pixels (row-major, 3 bytes a pixel, `width * height * 3` bytes) that
/// [`write_png`] encodes.
///
/// # Panics
/// Only if `width * height * 3` bytes cannot be addressed on this platform.
pub fn render(x_title: &str, panels: &[Panel<'_>], width: u32, height: u32) -> Vec<u8> {
    render_with_layout(x_title, panels, width, height).0.buf
}

// ---------------------------------------------------------------------------------------------
// Colours and limits.

const WHITE: [u8; 3] = [255, 255, 255];
const BLACK: [u8; 3] = [0, 0, 0];
const GRID: [u8; 3] = [222, 222, 222];
const LEGEND_BORDER: [u8; 3] = [150, 150, 150];

/// Data values are clamped to ±this before any arithmetic, so differences stay finite.
const VALUE_LIMIT: f64 = 1.0e300;
/// Pixel coordinates are clamped to ±this before clipping and casting.
const COORD_LIMIT: f64 = 1.0e7;
/// More ticks than this on one axis means the range cannot be divided sensibly.
const MAX_TICKS: f64 = 1000.0;

// ---------------------------------------------------------------------------------------------
// Geometry and canvas.

/// A half-open pixel rectangle `[x0, x1) × [y0, y1)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

impl Rect {
    fn new(x: i64, y: i64, w: i64, h: i64) -> Rect {
        Rect {
            x0: x,
            y0: y,
            x1: x.saturating_add(w.max(0)),
            y1: y.saturating_add(h.max(0)),
        }
    }

    fn w(&self) -> i64 {
        (self.x1 - self.x0).max(0)
    }

    fn h(&self) -> i64 {
        (self.y1 - self.y0).max(0)
    }

    fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }

    fn intersect(&self, o: &Rect) -> Rect {
        Rect {
            x0: self.x0.max(o.x0),
            y0: self.y0.max(o.y0),
            x1: self.x1.min(o.x1),
            y1: self.y1.min(o.y1),
        }
    }

    /// Grown by `d` pixels on every side.
    fn grow(&self, d: i64) -> Rect {
        Rect {
            x0: self.x0 - d,
            y0: self.y0 - d,
            x1: self.x1 + d,
            y1: self.y1 + d,
        }
    }
}

struct Canvas {
    w: i64,
    h: i64,
    buf: Vec<u8>,
}

impl Canvas {
    fn new(width: u32, height: u32) -> Canvas {
        let len = (width as usize)
            .checked_mul(height as usize)
            .and_then(|n| n.checked_mul(3))
            .expect("plot image too large to address");
        Canvas {
            w: i64::from(width),
            h: i64::from(height),
            buf: vec![255; len],
        }
    }

    fn bounds(&self) -> Rect {
        Rect::new(0, 0, self.w, self.h)
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3], clip: &Rect) {
        if clip.contains(x, y) && self.bounds().contains(x, y) {
            let i = ((y * self.w + x) * 3) as usize;
            self.buf[i..i + 3].copy_from_slice(&c);
        }
    }

    fn get(&self, x: i64, y: i64) -> [u8; 3] {
        if !self.bounds().contains(x, y) {
            return WHITE;
        }
        let i = ((y * self.w + x) * 3) as usize;
        [self.buf[i], self.buf[i + 1], self.buf[i + 2]]
    }

    fn fill(&mut self, r: Rect, c: [u8; 3], clip: &Rect) {
        let r = r.intersect(clip).intersect(&self.bounds());
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                self.put(x, y, c, clip);
            }
        }
    }

    /// A 1-pixel outline just inside `r`.
    fn outline(&mut self, r: Rect, c: [u8; 3], clip: &Rect) {
        if r.w() == 0 || r.h() == 0 {
            return;
        }
        self.fill(Rect::new(r.x0, r.y0, r.w(), 1), c, clip);
        self.fill(Rect::new(r.x0, r.y1 - 1, r.w(), 1), c, clip);
        self.fill(Rect::new(r.x0, r.y0, 1, r.h()), c, clip);
        self.fill(Rect::new(r.x1 - 1, r.y0, 1, r.h()), c, clip);
    }

    /// A line 2 pixels wide (Bresenham with a 2x2 brush) between pixel centres, drawn only
    /// inside `clip`. The segment is clipped to `clip` first, so its length is bounded.
    fn thick_line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3], clip: &Rect) {
        let Some((a, b)) = clip_segment(a, b, clip) else {
            return;
        };
        let (mut x, mut y) = (to_pixel(a.0), to_pixel(a.1));
        let (x1, y1) = (to_pixel(b.0), to_pixel(b.1));
        let dx = (x1 - x).abs();
        let dy = -(y1 - y).abs();
        let sx = if x < x1 { 1 } else { -1 };
        let sy = if y < y1 { 1 } else { -1 };
        let mut err = dx + dy;
        loop {
            self.brush(x, y, c, clip);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    fn brush(&mut self, x: i64, y: i64, c: [u8; 3], clip: &Rect) {
        for (ox, oy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            self.put(x + ox, y + oy, c, clip);
        }
    }

    /// A 4x4 dot centred on a lone point (one with no finite neighbour to join).
    fn dot(&mut self, p: (f64, f64), c: [u8; 3], clip: &Rect) {
        let (x, y) = (to_pixel(p.0), to_pixel(p.1));
        if clip.contains(x, y) {
            self.fill(Rect::new(x - 1, y - 1, 4, 4), c, clip);
        }
    }
}

/// Rounds a (clamped) pixel coordinate to an integer; never overflows.
fn to_pixel(v: f64) -> i64 {
    if v.is_nan() {
        return 0;
    }
    v.clamp(-COORD_LIMIT, COORD_LIMIT).round() as i64
}

/// Liang–Barsky clipping of the segment a→b to the pixel centres of `r`.
fn clip_segment(a: (f64, f64), b: (f64, f64), r: &Rect) -> Option<((f64, f64), (f64, f64))> {
    if r.w() == 0 || r.h() == 0 {
        return None;
    }
    let clamp = |v: f64| v.clamp(-COORD_LIMIT, COORD_LIMIT);
    let (ax, ay, bx, by) = (clamp(a.0), clamp(a.1), clamp(b.0), clamp(b.1));
    if [ax, ay, bx, by].iter().any(|v| v.is_nan()) {
        return None;
    }
    let (xmin, xmax) = (r.x0 as f64, (r.x1 - 1) as f64);
    let (ymin, ymax) = (r.y0 as f64, (r.y1 - 1) as f64);
    let (dx, dy) = (bx - ax, by - ay);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [
        (-dx, ax - xmin),
        (dx, xmax - ax),
        (-dy, ay - ymin),
        (dy, ymax - ay),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    if t0 > t1 {
        return None;
    }
    Some(((ax + t0 * dx, ay + t0 * dy), (ax + t1 * dx, ay + t1 * dy)))
}

// ---------------------------------------------------------------------------------------------
// Text: a 5x7 bitmap font, one byte a row, bit 4 the leftmost column.

const GLYPH_W: i64 = 5;
const GLYPH_H: i64 = 7;
/// Horizontal advance per character (glyph plus one column of spacing), in font pixels.
const ADVANCE: i64 = 6;

#[rustfmt::skip]
const FONT: [(char, [u8; 7]); 49] = [
    (' ', [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000]),
    ('0', [0b01110, 0b10001, 0b10011, 0b10101, 0b11001, 0b10001, 0b01110]),
    ('1', [0b00100, 0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110]),
    ('2', [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b01000, 0b11111]),
    ('3', [0b11111, 0b00010, 0b00100, 0b00010, 0b00001, 0b10001, 0b01110]),
    ('4', [0b00010, 0b00110, 0b01010, 0b10010, 0b11111, 0b00010, 0b00010]),
    ('5', [0b11111, 0b10000, 0b11110, 0b00001, 0b00001, 0b10001, 0b01110]),
    ('6', [0b00110, 0b01000, 0b10000, 0b11110, 0b10001, 0b10001, 0b01110]),
    ('7', [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b01000, 0b01000]),
    ('8', [0b01110, 0b10001, 0b10001, 0b01110, 0b10001, 0b10001, 0b01110]),
    ('9', [0b01110, 0b10001, 0b10001, 0b01111, 0b00001, 0b00010, 0b01100]),
    ('A', [0b01110, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001]),
    ('B', [0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110]),
    ('C', [0b01110, 0b10001, 0b10000, 0b10000, 0b10000, 0b10001, 0b01110]),
    ('D', [0b11100, 0b10010, 0b10001, 0b10001, 0b10001, 0b10010, 0b11100]),
    ('E', [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111]),
    ('F', [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b10000]),
    ('G', [0b01110, 0b10001, 0b10000, 0b10111, 0b10001, 0b10001, 0b01111]),
    ('H', [0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001]),
    ('I', [0b01110, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110]),
    ('J', [0b00111, 0b00010, 0b00010, 0b00010, 0b00010, 0b10010, 0b01100]),
    ('K', [0b10001, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010, 0b10001]),
    ('L', [0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b11111]),
    ('M', [0b10001, 0b11011, 0b10101, 0b10101, 0b10001, 0b10001, 0b10001]),
    ('N', [0b10001, 0b10001, 0b11001, 0b10101, 0b10011, 0b10001, 0b10001]),
    ('O', [0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110]),
    ('P', [0b11110, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000, 0b10000]),
    ('Q', [0b01110, 0b10001, 0b10001, 0b10001, 0b10101, 0b10010, 0b01101]),
    ('R', [0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001]),
    ('S', [0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110]),
    ('T', [0b11111, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100]),
    ('U', [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110]),
    ('V', [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100]),
    ('W', [0b10001, 0b10001, 0b10001, 0b10101, 0b10101, 0b10101, 0b01010]),
    ('X', [0b10001, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001, 0b10001]),
    ('Y', [0b10001, 0b10001, 0b10001, 0b01010, 0b00100, 0b00100, 0b00100]),
    ('Z', [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b11111]),
    ('.', [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b01100]),
    (',', [0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b00100, 0b01000]),
    ('-', [0b00000, 0b00000, 0b00000, 0b11111, 0b00000, 0b00000, 0b00000]),
    ('+', [0b00000, 0b00100, 0b00100, 0b11111, 0b00100, 0b00100, 0b00000]),
    ('(', [0b00010, 0b00100, 0b01000, 0b01000, 0b01000, 0b00100, 0b00010]),
    (')', [0b01000, 0b00100, 0b00010, 0b00010, 0b00010, 0b00100, 0b01000]),
    ('/', [0b00000, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b00000]),
    ('%', [0b11000, 0b11001, 0b00010, 0b00100, 0b01000, 0b10011, 0b00011]),
    ('_', [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b11111]),
    (':', [0b00000, 0b01100, 0b01100, 0b00000, 0b01100, 0b01100, 0b00000]),
    ('=', [0b00000, 0b00000, 0b11111, 0b00000, 0b11111, 0b00000, 0b00000]),
    ('?', [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b00000, 0b00100]),
];

/// The glyph for `c`: lowercase letters use the uppercase glyphs, unknown characters `?`.
fn glyph(c: char) -> [u8; 7] {
    let c = c.to_ascii_uppercase();
    FONT.iter()
        .find(|(k, _)| *k == c)
        .or_else(|| FONT.iter().find(|(k, _)| *k == '?'))
        .map(|(_, g)| *g)
        .unwrap_or([0; 7])
}

/// Width in pixels of `s` drawn at `scale`.
fn text_width(s: &str, scale: i64) -> i64 {
    let n = s.chars().count() as i64;
    if n == 0 {
        0
    } else {
        (n * ADVANCE - 1) * scale
    }
}

/// Draws `s` with its top-left corner at (x, y), each font pixel a `scale`×`scale` square.
fn draw_text(cv: &mut Canvas, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3], clip: &Rect) {
    let clip = clip.intersect(&cv.bounds());
    let mut cx = x;
    for ch in s.chars() {
        if cx >= clip.x1 {
            break;
        }
        if cx + GLYPH_W * scale > clip.x0 {
            let g = glyph(ch);
            for (row, bits) in (0_i64..).zip(g) {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        let r = Rect::new(cx + col * scale, y + row * scale, scale, scale);
                        cv.fill(r, c, &clip);
                    }
                }
            }
        }
        cx += ADVANCE * scale;
    }
}

// ---------------------------------------------------------------------------------------------
// Ranges and ticks.

/// Finite extent of the values `f` picks from the points of `series`, if any.
fn extent<'a>(
    series: impl Iterator<Item = &'a Series<'a>>,
    f: impl Fn(&(f64, f64)) -> f64,
) -> Option<(f64, f64)> {
    let mut out: Option<(f64, f64)> = None;
    for s in series {
        for p in s
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
        {
            let v = f(p).clamp(-VALUE_LIMIT, VALUE_LIMIT);
            out = Some(match out {
                None => (v, v),
                Some((lo, hi)) => (lo.min(v), hi.max(v)),
            });
        }
    }
    out
}

/// Whether `[lo, hi]` is too narrow to divide into ticks reliably.
fn too_narrow(lo: f64, hi: f64) -> bool {
    let span = hi - lo;
    !(span > lo.abs().max(hi.abs()) * 1e-9 && span > 1e-200)
}

/// The y range of `panel`, made finite, ordered and non-empty.
fn y_range(panel: &Panel<'_>) -> (f64, f64) {
    let data = extent(panel.series.iter(), |p| p.1);
    let (mut lo, mut hi) = (panel.y_min, panel.y_max);
    if !lo.is_finite() || !hi.is_finite() {
        let (dlo, dhi) = match data {
            Some((a, b)) => {
                let (a, b) = (
                    if hi.is_finite() { a.min(hi) } else { a },
                    if lo.is_finite() { b.max(lo) } else { b },
                );
                let pad = (b - a) * 0.05;
                (a - pad, b + pad)
            }
            None => (0.0, 1.0),
        };
        if !lo.is_finite() {
            lo = if hi.is_finite() { dlo.min(hi) } else { dlo };
        }
        if !hi.is_finite() {
            hi = dhi.max(lo);
        }
    }
    let (mut lo, mut hi) = (
        lo.clamp(-VALUE_LIMIT, VALUE_LIMIT),
        hi.clamp(-VALUE_LIMIT, VALUE_LIMIT),
    );
    if lo > hi {
        std::mem::swap(&mut lo, &mut hi);
    }
    if too_narrow(lo, hi) {
        let c = lo / 2.0 + hi / 2.0;
        let half = (c.abs() * 0.05).max(0.5);
        (c - half, c + half)
    } else {
        (lo, hi)
    }
}

/// The shared x range: from min(0, data) to max(0, data), padded when of zero width.
fn x_range(panels: &[Panel<'_>]) -> (f64, f64) {
    let (lo, hi) = extent(panels.iter().flat_map(|p| p.series.iter()), |p| p.0)
        .map_or((0.0, 1.0), |(a, b)| (a.min(0.0), b.max(0.0)));
    if too_narrow(lo, hi) {
        (lo, lo + (lo.abs() * 0.1).max(1.0))
    } else {
        (lo, hi)
    }
}

/// A 1-2-5 step dividing `span` into about `target` intervals.
fn nice_step(span: f64, target: usize) -> f64 {
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.5 {
        2.0
    } else if norm < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// Tick values in `[lo, hi]` at a 1-2-5 step, and the step (`(vec![lo, hi], span)` when
/// the range cannot be divided).
fn ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let span = hi - lo;
    let step = nice_step(span, target);
    let fallback = (vec![lo, hi], span);
    if !(step.is_finite() && step > 0.0) {
        return fallback;
    }
    let (k0, k1) = ((lo / step).ceil(), (hi / step + 1e-9).floor());
    if !(k0.is_finite() && k1.is_finite()) || k1 - k0 > MAX_TICKS || k1 < k0 {
        return fallback;
    }
    let mut out = Vec::new();
    let mut k = k0;
    while k <= k1 {
        let v = k * step;
        // Snap values that should be zero (avoids "-0" and 1e-17 labels).
        out.push(if v.abs() < step * 1e-6 { 0.0 } else { v });
        k += 1.0;
    }
    (out, step)
}

/// A tick label for `v` with a precision suited to `step`.
fn format_tick(v: f64, step: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return "0".to_string();
    }
    let max = v.abs();
    if max < 1e7 && step >= 1.0 {
        format!("{v:.0}")
    } else if max < 1e7 && step >= 1e-4 {
        let decimals = (-step.log10() - 1e-9).ceil().clamp(0.0, 6.0) as usize;
        format!("{v:.decimals$}")
    } else {
        let prec = (max.log10().floor() - step.log10().floor()).clamp(0.0, 6.0) as usize;
        format!("{v:.prec$e}")
    }
}

/// Maps `v` in `[lo, hi]` linearly onto `[p_lo, p_hi]` (pixel centres), clamped.
fn map(v: f64, lo: f64, hi: f64, p_lo: i64, p_hi: i64) -> f64 {
    let v = v.clamp(-VALUE_LIMIT, VALUE_LIMIT);
    let t = (v - lo) / (hi - lo);
    let p = p_lo as f64 + t * (p_hi - p_lo) as f64;
    if p.is_nan() {
        p_lo as f64
    } else {
        p.clamp(-COORD_LIMIT, COORD_LIMIT)
    }
}

// ---------------------------------------------------------------------------------------------
// Layout and drawing.

/// Where one panel's parts ended up (for tests).
#[derive(Clone, Copy, Debug)]
#[cfg_attr(not(test), allow(dead_code))]
struct PanelLayout {
    /// The plot area, inside the axes box; data pixels lie only here.
    plot: Rect,
    /// The title's text.
    title: Rect,
    /// The legend box, if drawn (it lies inside `plot`).
    legend: Option<Rect>,
}

fn render_with_layout(
    x_title: &str,
    panels: &[Panel<'_>],
    width: u32,
    height: u32,
) -> (Canvas, Vec<PanelLayout>) {
    let mut cv = Canvas::new(width, height);
    let mut layouts = Vec::new();
    if panels.is_empty() || width == 0 || height == 0 {
        return (cv, layouts);
    }
    let (w, h) = (cv.w, cv.h);
    let n = panels.len() as i64;
    let s = (w.min(h) / 300).clamp(1, 4);
    let text_h = GLYPH_H * s;
    let tick_len = 3 * s;
    let label_gap = 3 * s;
    let inset = 4 * s;

    // Vertical layout.
    let top = 6 * s;
    let x_title_h = if x_title.is_empty() {
        0
    } else {
        5 * s + text_h
    };
    let bottom = tick_len + label_gap + text_h + x_title_h + 6 * s;
    let gap = 11 * s;
    let panel_h = ((h - top - bottom - gap * (n - 1)) / n).max(0);

    // Y ticks per panel (their count depends only on the panel's height).
    let y_ranges: Vec<(f64, f64)> = panels.iter().map(y_range).collect();
    let y_target = ((panel_h / (22 * s)) as usize).clamp(2, 10);
    let y_ticks: Vec<(Vec<f64>, f64)> = y_ranges
        .iter()
        .map(|&(lo, hi)| ticks(lo, hi, y_target))
        .collect();
    let y_labels: Vec<Vec<String>> = y_ticks
        .iter()
        .map(|(t, step)| t.iter().map(|&v| format_tick(v, *step)).collect())
        .collect();
    let widest_y = y_labels
        .iter()
        .flatten()
        .map(|l| text_width(l, s))
        .max()
        .unwrap_or(0);
    let left = 5 * s + widest_y + label_gap + tick_len;

    // X ticks: as many as fit side by side without touching.
    let (x_lo, x_hi) = x_range(panels);
    let provisional_w = (w - left - 8 * s).max(0);
    let mut x_target = ((provisional_w / (40 * s)) as usize).clamp(2, 12);
    let (x_ticks, x_labels) = loop {
        let (t, step) = ticks(x_lo, x_hi, x_target);
        let labels: Vec<String> = t.iter().map(|&v| format_tick(v, step)).collect();
        let widest = labels.iter().map(|l| text_width(l, s)).max().unwrap_or(0);
        let needed = (widest + 3 * ADVANCE * s) * labels.len() as i64;
        if needed <= provisional_w || x_target <= 2 {
            break (t, labels);
        }
        x_target -= 1;
    };
    let last_half = x_labels.last().map_or(0, |l| text_width(l, s) / 2);
    let right = (8 * s).max(last_half + 2 * s);
    let plot_x0 = left + 1;
    let plot_x1 = (w - right - 1).max(plot_x0);

    for (i, panel) in panels.iter().enumerate() {
        let box_y0 = top + i as i64 * (panel_h + gap);
        let frame = Rect::new(left, box_y0, plot_x1 + 1 - left, panel_h);
        let plot = Rect {
            x0: frame.x0 + 1,
            y0: frame.y0 + 1,
            x1: (frame.x1 - 1).max(frame.x0 + 1),
            y1: (frame.y1 - 1).max(frame.y0 + 1),
        }
        .intersect(&cv.bounds());
        let (y_lo, y_hi) = y_ranges[i];
        let px = |x: f64| map(x, x_lo, x_hi, plot.x0, plot.x1 - 1);
        let py = |y: f64| map(y, y_lo, y_hi, plot.y1 - 1, plot.y0);
        let everywhere = cv.bounds();

        // Grid (skipping lines on the box itself).
        let y_rows: Vec<i64> = y_ticks[i].0.iter().map(|&v| to_pixel(py(v))).collect();
        let x_cols: Vec<i64> = x_ticks.iter().map(|&v| to_pixel(px(v))).collect();
        for &r in &y_rows {
            if r > plot.y0 && r < plot.y1 - 1 {
                cv.fill(Rect::new(plot.x0, r, plot.w(), 1), GRID, &plot);
            }
        }
        for &c in &x_cols {
            if c > plot.x0 && c < plot.x1 - 1 {
                cv.fill(Rect::new(c, plot.y0, 1, plot.h()), GRID, &plot);
            }
        }

        // Data.
        for series in &panel.series {
            let mut prev: Option<(f64, f64)> = None;
            let mut run = 0usize;
            for &(x, y) in series.points {
                if !(x.is_finite() && y.is_finite()) {
                    if let (1, Some(p)) = (run, prev) {
                        cv.dot(p, series.rgb, &plot);
                    }
                    prev = None;
                    run = 0;
                    continue;
                }
                let p = (px(x), py(y));
                if let Some(q) = prev {
                    cv.thick_line(q, p, series.rgb, &plot);
                }
                prev = Some(p);
                run += 1;
            }
            if let (1, Some(p)) = (run, prev) {
                cv.dot(p, series.rgb, &plot);
            }
        }

        // Axes box and outward tick marks.
        let frame_in_bounds = frame.intersect(&everywhere);
        if frame_in_bounds.w() > 0 && frame_in_bounds.h() > 0 {
            cv.outline(frame, BLACK, &everywhere);
        }
        if plot.h() > 1 {
            for &r in &y_rows {
                cv.fill(
                    Rect::new(frame.x0 - tick_len, r, tick_len, 1),
                    BLACK,
                    &everywhere,
                );
            }
        }
        if plot.w() > 1 {
            for &c in &x_cols {
                cv.fill(Rect::new(c, frame.y1, 1, tick_len), BLACK, &everywhere);
            }
        }

        // Y tick labels, right-aligned, centred on their tick.
        if plot.h() > 1 {
            for (label, &r) in y_labels[i].iter().zip(&y_rows) {
                let x = frame.x0 - tick_len - label_gap - text_width(label, s);
                draw_text(&mut cv, x, r - text_h / 2, label, s, BLACK, &everywhere);
            }
        }

        // Title, top left inside the box, on a white backing.
        let title = Rect::new(
            plot.x0 + inset,
            plot.y0 + inset,
            text_width(panel.title, s),
            if panel.title.is_empty() { 0 } else { text_h },
        );
        if !panel.title.is_empty() {
            cv.fill(title.grow(s), WHITE, &plot);
            draw_text(&mut cv, title.x0, title.y0, panel.title, s, BLACK, &plot);
        }

        let legend = draw_legend(&mut cv, panel, &plot, &title, s);
        layouts.push(PanelLayout {
            plot,
            title,
            legend,
        });
    }

    // X tick labels and title under the bottom panel.
    if let Some(last) = layouts.last() {
        let plot = last.plot;
        let everywhere = cv.bounds();
        let label_y = plot.y1 + 1 + tick_len + label_gap;
        if plot.w() > 1 {
            for (label, &v) in x_labels.iter().zip(&x_ticks) {
                let c = to_pixel(map(v, x_lo, x_hi, plot.x0, plot.x1 - 1));
                let x = c - text_width(label, s) / 2;
                draw_text(&mut cv, x, label_y, label, s, BLACK, &everywhere);
            }
        }
        if !x_title.is_empty() {
            let cx = plot.x0 + plot.w() / 2;
            let x = cx - text_width(x_title, s) / 2;
            let y = label_y + text_h + 5 * s;
            draw_text(&mut cv, x, y, x_title, s, BLACK, &everywhere);
        }
    }
    (cv, layouts)
}

/// Draws the legend of `panel` where it (with a little clearance) hides the fewest data
/// pixels, never over the title: in one column or one row, anywhere inside `plot`, preferring
/// places near a corner, and the top right, among equals. Returns its box, or `None` when no
/// series has a label.
fn draw_legend(
    cv: &mut Canvas,
    panel: &Panel<'_>,
    plot: &Rect,
    title: &Rect,
    s: i64,
) -> Option<Rect> {
    let entries: Vec<&Series<'_>> = panel
        .series
        .iter()
        .filter(|e| !e.label.is_empty())
        .collect();
    if entries.is_empty() || plot.w() < 2 || plot.h() < 2 {
        return None;
    }
    let pad = 3 * s;
    let swatch_w = 12 * s;
    let swatch_gap = 3 * s;
    let line_h = 10 * s;
    let entry_gap = 8 * s;
    let text_h = GLYPH_H * s;
    let inset = 4 * s;
    let n = entries.len() as i64;
    let entry_w: Vec<i64> = entries
        .iter()
        .map(|e| swatch_w + swatch_gap + text_width(e.label, s))
        .collect();
    let column = (
        pad + entry_w.iter().copied().max().unwrap_or(0) + pad,
        pad + (n - 1) * line_h + text_h + pad,
    );
    let row = (
        pad + entry_w.iter().sum::<i64>() + (n - 1) * entry_gap + pad,
        pad + text_h + pad,
    );

    // Summed-area table of what the legend would hide: data pixels, and the title (never).
    let (pw, ph) = (plot.w(), plot.h());
    let stride = (pw + 1) as usize;
    let mut sat = vec![0_i64; stride * (ph + 1) as usize];
    let title_zone = title.grow(2 * s);
    for y in 0..ph {
        let mut acc = 0;
        for x in 0..pw {
            let (gx, gy) = (plot.x0 + x, plot.y0 + y);
            acc += if title.h() > 0 && title_zone.contains(gx, gy) {
                1 << 32
            } else {
                let c = cv.get(gx, gy);
                i64::from(c != WHITE && c != GRID)
            };
            let i = (y as usize + 1) * stride + x as usize + 1;
            sat[i] = sat[i - stride] + acc;
        }
    }
    let hidden = |r: &Rect| -> i64 {
        let r = r.intersect(plot);
        if r.w() == 0 || r.h() == 0 {
            return 0;
        }
        let at = |x: i64, y: i64| sat[(y - plot.y0) as usize * stride + (x - plot.x0) as usize];
        at(r.x1, r.y1) - at(r.x0, r.y1) - at(r.x1, r.y0) + at(r.x0, r.y0)
    };

    // Positions from top right, leftwards then downwards; lexicographic (hidden, distance
    // to the nearest corner) with the first found winning ties.
    let mut best: Option<(i64, i64, Rect, bool)> = None;
    for (is_row, (lw, lh)) in [(false, column), (true, row)] {
        let (xa, ya) = (plot.x0 + inset, plot.y0 + inset);
        let (xb, yb) = (
            (plot.x1 - inset - lw).max(xa),
            (plot.y1 - inset - lh).max(ya),
        );
        if is_row && (lw > pw - 2 * inset || lh > ph - 2 * inset) {
            continue;
        }
        let step_x = ((xb - xa) / 150).max(s);
        let step_y = ((yb - ya) / 150).max(s);
        let mut y = ya;
        loop {
            let mut x = xb;
            loop {
                let r = Rect::new(x, y, lw, lh);
                let cost = hidden(&r.grow(3 * s));
                let dist = (x - xa).min(xb - x) + (y - ya).min(yb - y);
                if best.is_none_or(|(c, d, _, _)| (cost, dist) < (c, d)) {
                    best = Some((cost, dist, r, is_row));
                }
                if x == xa {
                    break;
                }
                x = (x - step_x).max(xa);
            }
            if y == yb {
                break;
            }
            y = (y + step_y).min(yb);
        }
    }
    let (_, _, r, is_row) = best?;

    cv.fill(r, WHITE, plot);
    cv.outline(r, LEGEND_BORDER, plot);
    let (mut x, mut y) = (r.x0 + pad, r.y0 + pad);
    for (e, w) in entries.iter().zip(&entry_w) {
        let sw = Rect::new(x, y + text_h / 2 - s, swatch_w, 2 * s);
        cv.fill(sw, e.rgb, plot);
        draw_text(cv, sw.x1 + swatch_gap, y, e.label, s, BLACK, plot);
        if is_row {
            x += w + entry_gap;
        } else {
            y += line_h;
        }
    }
    Some(r.intersect(plot))
}

/// The learning curve of a training run: validation outcomes and training success over
/// episodes, and the mean training return per pursuer.
pub fn curve(path: &Path, rows: &[super::CurveRow]) -> std::io::Result<()> {
    let pick = |f: fn(&super::CurveRow) -> f64| -> Vec<(f64, f64)> {
        rows.iter().map(|r| (r.episode as f64, f(r))).collect()
    };
    let (succ, coll, tout, train, ret) = (
        pick(|r| r.val_success),
        pick(|r| r.val_collision),
        pick(|r| r.val_timeout),
        pick(|r| r.train_success),
        pick(|r| r.train_return),
    );
    let panels = [
        Panel {
            title: "validation outcomes and training success",
            y_min: 0.0,
            y_max: 1.0,
            series: vec![
                Series {
                    label: "val success",
                    rgb: [0, 110, 200],
                    points: &succ,
                },
                Series {
                    label: "val collision",
                    rgb: [210, 40, 40],
                    points: &coll,
                },
                Series {
                    label: "val timeout",
                    rgb: [230, 150, 0],
                    points: &tout,
                },
                Series {
                    label: "train success",
                    rgb: [120, 120, 120],
                    points: &train,
                },
            ],
        },
        Panel {
            title: "training return per pursuer",
            y_min: f64::NAN,
            y_max: f64::NAN,
            series: vec![Series {
                label: "return",
                rgb: [30, 140, 60],
                points: &ret,
            }],
        },
    ];
    write_png(path, "episode", &panels, 900, 600)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RED: [u8; 3] = [255, 0, 0];

    fn temp_png(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("plot-test-{}-{name}.png", std::process::id()))
    }

    /// Every pixel of `cv` equal to `c`.
    fn pixels_of(cv: &Canvas, c: [u8; 3]) -> Vec<(i64, i64)> {
        let mut out = Vec::new();
        for y in 0..cv.h {
            for x in 0..cv.w {
                if cv.get(x, y) == c {
                    out.push((x, y));
                }
            }
        }
        out
    }

    fn dark_in(cv: &Canvas, r: &Rect) -> usize {
        let mut n = 0;
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                if cv.get(x, y).iter().all(|&v| v < 100) {
                    n += 1;
                }
            }
        }
        n
    }

    #[test]
    fn png_file_decodes_to_requested_size() {
        let pts = [(0.0, 0.1), (50.0, 0.6), (100.0, 0.9)];
        let panels = [Panel {
            title: "validation success",
            y_min: 0.0,
            y_max: 1.0,
            series: vec![Series {
                label: "success",
                rgb: [0, 120, 0],
                points: &pts,
            }],
        }];
        let path = temp_png("decode");
        write_png(&path, "episode", &panels, 321, 207).unwrap();
        let file = std::io::BufReader::new(File::open(&path).unwrap());
        let mut reader = png::Decoder::new(file).read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!((info.width, info.height), (321, 207));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        assert_eq!(buf, render("episode", &panels, 321, 207));
    }

    #[test]
    fn zero_size_png_is_an_error_not_a_panic() {
        let path = temp_png("zero");
        let err = write_png(&path, "x", &[], 0, 10).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert!(!path.exists());
        assert!(render("x", &[], 0, 10).is_empty());
    }

    #[test]
    fn red_series_stays_inside_its_plot_area() {
        // Values far outside the y range must be clipped, not drawn over other panels.
        let top_pts = [(0.0, 0.5), (10.0, 0.5)];
        let red_pts = [
            (0.0, 0.5),
            (2.0, 9.0),
            (4.0, -7.0),
            (6.0, 1e300),
            (8.0, -f64::MAX),
            (10.0, 0.5),
        ];
        let panels = [
            Panel {
                title: "top",
                y_min: 0.0,
                y_max: 1.0,
                series: vec![Series {
                    label: "blue",
                    rgb: [0, 0, 255],
                    points: &top_pts,
                }],
            },
            Panel {
                title: "bottom",
                y_min: 0.0,
                y_max: 1.0,
                series: vec![Series {
                    label: "red",
                    rgb: RED,
                    points: &red_pts,
                }],
            },
        ];
        let (cv, lay) = render_with_layout("step", &panels, 500, 400);
        let plot = lay[1].plot;
        let legend = lay[1].legend.expect("a labelled series has a legend");
        let red = pixels_of(&cv, RED);
        let outside: Vec<_> = red.iter().filter(|p| !plot.contains(p.0, p.1)).collect();
        assert!(outside.is_empty(), "red outside the plot area: {outside:?}");
        let data = red.iter().filter(|p| !legend.contains(p.0, p.1)).count();
        // The zig-zag crosses the plot area top to bottom several times.
        assert!(data as i64 > 4 * plot.h(), "only {data} red data pixels");
        // Clipped lines reach the top and bottom rows of the area.
        assert!(red.iter().any(|p| p.1 == plot.y0));
        assert!(red.iter().any(|p| p.1 == plot.y1 - 1));
    }

    #[test]
    fn y_max_is_drawn_at_the_top_and_y_min_at_the_bottom() {
        // (y, expected rows of the red line relative to the plot area; None: clipped away).
        let cases: [(f64, Option<bool>); 4] = [
            (1.0, Some(true)),
            (0.0, Some(false)),
            (3.0, None),
            (-2.0, None),
        ];
        for (y, at_top) in cases {
            let pts = [(0.0, y), (10.0, y)];
            let panels = [Panel {
                title: "",
                y_min: 0.0,
                y_max: 1.0,
                series: vec![Series {
                    label: "",
                    rgb: RED,
                    points: &pts,
                }],
            }];
            let (cv, lay) = render_with_layout("", &panels, 400, 300);
            let plot = lay[0].plot;
            assert!(lay[0].legend.is_none());
            let red = pixels_of(&cv, RED);
            let Some(at_top) = at_top else {
                assert!(red.is_empty(), "y={y} lies outside the range: {red:?}");
                continue;
            };
            assert!(red.len() as i64 >= plot.w(), "line at y={y} too short");
            let (min_row, max_row) = (
                red.iter().map(|p| p.1).min().unwrap(),
                red.iter().map(|p| p.1).max().unwrap(),
            );
            if at_top {
                assert_eq!(min_row, plot.y0, "y={y}");
                assert!(max_row <= plot.y0 + 2, "y={y}: rows {min_row}..={max_row}");
            } else {
                assert_eq!(max_row, plot.y1 - 1, "y={y}");
                assert!(min_row >= plot.y1 - 3, "y={y}: rows {min_row}..={max_row}");
            }
        }
    }

    #[test]
    fn x_axis_starts_at_zero_and_ends_at_the_data() {
        let pts = [(20.0, 0.5), (80.0, 0.5)];
        let panels = [Panel {
            title: "",
            y_min: 0.0,
            y_max: 1.0,
            series: vec![Series {
                label: "",
                rgb: RED,
                points: &pts,
            }],
        }];
        let (cv, lay) = render_with_layout("", &panels, 600, 300);
        let plot = lay[0].plot;
        let red = pixels_of(&cv, RED);
        let min_col = red.iter().map(|p| p.0).min().unwrap();
        let max_col = red.iter().map(|p| p.0).max().unwrap();
        let expect_min = plot.x0 as f64 + 0.25 * (plot.w() - 1) as f64;
        assert!(
            (min_col as f64 - expect_min).abs() <= 2.0,
            "{min_col} vs {expect_min}"
        );
        assert!(max_col >= plot.x1 - 2, "{max_col} vs {}", plot.x1);
    }

    #[test]
    fn non_finite_points_leave_a_gap_and_lone_points_show() {
        let pts = [
            (0.0, 0.5),
            (4.0, 0.5),
            (5.0, f64::NAN),
            (6.0, 0.5),
            (10.0, 0.5),
            (f64::INFINITY, 0.5),
            (12.0, 0.2),
            (13.0, f64::NEG_INFINITY),
        ];
        let panels = [Panel {
            title: "",
            y_min: 0.0,
            y_max: 1.0,
            series: vec![Series {
                label: "",
                rgb: RED,
                points: &pts,
            }],
        }];
        let (cv, lay) = render_with_layout("", &panels, 600, 300);
        let plot = lay[0].plot;
        // The x range ends at the last point with both coordinates finite: 12.
        let col = |x: f64| to_pixel(map(x, 0.0, 12.0, plot.x0, plot.x1 - 1));
        let red = pixels_of(&cv, RED);
        let in_cols = |a: i64, b: i64| red.iter().filter(|p| p.0 >= a && p.0 <= b).count();
        assert_eq!(
            in_cols(col(4.0) + 3, col(6.0) - 3),
            0,
            "NaN must break the line"
        );
        assert_eq!(
            in_cols(col(10.0) + 3, col(12.0) - 3),
            0,
            "inf must break the line"
        );
        assert!(
            in_cols(col(12.0) - 2, col(12.0) + 2) > 0,
            "lone point is drawn"
        );
        assert!(in_cols(col(0.0), col(4.0)) as i64 >= col(4.0) - col(0.0));
    }

    #[test]
    fn degenerate_input_does_not_panic() {
        let one = [(0.0, 0.5)];
        let nans = [(f64::NAN, f64::NAN), (f64::INFINITY, f64::NEG_INFINITY)];
        let huge = [
            (f64::MAX, f64::MAX),
            (-f64::MAX, -f64::MAX),
            (f64::MIN_POSITIVE, 1e-308),
            (1e300, -1e300),
        ];
        let zero_x = [(0.0, 1.0), (0.0, 2.0)];
        let sizes = [(1, 1), (2, 300), (300, 2), (7, 9), (60, 40), (640, 480)];
        let bounds = [
            (0.0, 1.0),
            (1.0, 1.0),
            (1.0, 0.0),
            (f64::NAN, f64::NAN),
            (f64::NEG_INFINITY, f64::INFINITY),
            (-f64::MAX, f64::MAX),
            (f64::MAX, f64::MAX),
            (0.0, f64::NAN),
            (1e-320, 2e-320),
        ];
        for pts in [&one[..], &nans, &huge, &zero_x, &[]] {
            for &(y_min, y_max) in &bounds {
                let panels = [
                    Panel {
                        title: "T",
                        y_min,
                        y_max,
                        series: vec![Series {
                            label: "s",
                            rgb: RED,
                            points: pts,
                        }],
                    },
                    Panel {
                        title: "",
                        y_min,
                        y_max,
                        series: vec![],
                    },
                ];
                for &(w, h) in &sizes {
                    let buf = render("x", &panels, w, h);
                    assert_eq!(buf.len(), (w * h * 3) as usize);
                }
            }
        }
        for &(w, h) in &sizes {
            assert!(render("", &[], w, h).iter().all(|&b| b == 255));
        }
        // A lone point at the x origin (zero-width x range) is visible.
        let panels = [Panel {
            title: "",
            y_min: 0.0,
            y_max: 1.0,
            series: vec![Series {
                label: "",
                rgb: RED,
                points: &one,
            }],
        }];
        let (cv, _) = render_with_layout("", &panels, 200, 100);
        assert!(!pixels_of(&cv, RED).is_empty());
    }

    #[test]
    fn title_is_drawn_in_dark_pixels_at_its_place() {
        let pts = [(0.0, 0.0), (1.0, 1.0)];
        let make = |title| {
            [Panel {
                title,
                y_min: 0.0,
                y_max: 1.0,
                series: vec![Series {
                    label: "",
                    rgb: [200, 200, 255],
                    points: &pts,
                }],
            }]
        };
        let (with, lay) = render_with_layout("", &make("TRAINING RETURN"), 600, 300);
        let r = lay[0].title;
        assert!(r.w() > 0 && r.h() > 0);
        assert!(
            lay[0].plot.contains(r.x0, r.y0),
            "title inside the plot box"
        );
        let dark = dark_in(&with, &r);
        // Roughly a third of a 5x7 cell is ink.
        assert!(dark as i64 > r.w() * r.h() / 6, "only {dark} dark pixels");
        let (without, _) = render_with_layout("", &make(""), 600, 300);
        assert_eq!(dark_in(&without, &r), 0);
    }

    #[test]
    fn glyphs_are_drawn_as_their_bitmaps() {
        let mut cv = Canvas::new(20, 20);
        let all = cv.bounds();
        draw_text(&mut cv, 1, 2, "1", 2, BLACK, &all);
        let g = glyph('1');
        for y in 0..20_i64 {
            for x in 0..20_i64 {
                let (gx, gy) = ((x - 1).div_euclid(2), (y - 2).div_euclid(2));
                let ink = (0..GLYPH_W).contains(&gx)
                    && (0..GLYPH_H).contains(&gy)
                    && g[gy as usize] & (1 << (GLYPH_W - 1 - gx)) != 0;
                assert_eq!(cv.get(x, y) == BLACK, ink, "pixel ({x}, {y})");
            }
        }
        assert_eq!(glyph('e'), glyph('E'));
        assert_eq!(glyph('~'), glyph('?'));
        assert_eq!(text_width("ab", 1), 11);
    }

    #[test]
    fn ticks_are_nice_and_labels_clean() {
        let (t, step) = ticks(0.0, 1.0, 5);
        assert_eq!(step, 0.2);
        let labels: Vec<String> = t.iter().map(|&v| format_tick(v, step)).collect();
        assert_eq!(labels, ["0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let (t, step) = ticks(-1.0, 1.0, 4);
        let labels: Vec<String> = t.iter().map(|&v| format_tick(v, step)).collect();
        assert_eq!(labels, ["-1.0", "-0.5", "0", "0.5", "1.0"]);
        let (t, step) = ticks(0.0, 48000.0, 5);
        assert_eq!(step, 10000.0);
        assert_eq!(format_tick(t[3], step), "30000");
        assert_eq!(format_tick(2.0e7, 1.0e7), "2e7");
        assert_eq!(format_tick(1.5e-5, 5e-6), "1.5e-5");
        let (t, _) = ticks(-1e300, 1e300, 5);
        assert!(t.len() >= 2 && t.len() <= 12);
    }
}
