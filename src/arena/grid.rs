//! A uniform grid over the sample points, for exact nearest and k-nearest queries without
//! scanning every sample.

use crate::geom::{dist, Vec2};

/// Buckets of sample indices on a regular grid (compressed rows: `starts[c]..starts[c+1]`
/// indexes `items` for cell `c`).
#[derive(Debug, Clone)]
pub struct SampleGrid {
    origin: Vec2,
    cell: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl SampleGrid {
    /// Indexes `samples` with square cells of side `cell` (mm).
    pub fn new(samples: &[Vec2], cell: f64) -> SampleGrid {
        let (mut lo, mut hi) = (Vec2::new(0.0, 0.0), Vec2::new(0.0, 0.0));
        if let Some(first) = samples.first() {
            lo = *first;
            hi = *first;
        }
        for s in samples {
            lo = lo.inf(s);
            hi = hi.sup(s);
        }
        let nx = (((hi.x - lo.x) / cell).floor() as usize) + 1;
        let ny = (((hi.y - lo.y) / cell).floor() as usize) + 1;
        let mut counts = vec![0u32; nx * ny + 1];
        let cell_of = |p: &Vec2| {
            let cx = (((p.x - lo.x) / cell).floor() as usize).min(nx - 1);
            let cy = (((p.y - lo.y) / cell).floor() as usize).min(ny - 1);
            cy * nx + cx
        };
        for s in samples {
            counts[cell_of(s) + 1] += 1;
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; samples.len()];
        for (i, s) in samples.iter().enumerate() {
            let c = cell_of(s);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        SampleGrid {
            origin: lo,
            cell,
            nx,
            ny,
            starts,
            items,
        }
    }

    fn clamp_cell(&self, p: Vec2) -> (i64, i64) {
        let cx = ((p.x - self.origin.x) / self.cell).floor();
        let cy = ((p.y - self.origin.y) / self.cell).floor();
        let cx = if cx.is_finite() {
            cx.clamp(0.0, (self.nx - 1) as f64)
        } else {
            0.0
        };
        let cy = if cy.is_finite() {
            cy.clamp(0.0, (self.ny - 1) as f64)
        } else {
            0.0
        };
        (cx as i64, cy as i64)
    }

    /// Calls `f` with every sample index in the cells at Chebyshev distance exactly `r`
    /// from `(cx, cy)`. Returns false when the ring lies wholly outside the grid.
    fn ring(&self, cx: i64, cy: i64, r: i64, mut f: impl FnMut(usize)) -> bool {
        let (nx, ny) = (self.nx as i64, self.ny as i64);
        if cx - r < 0 && cy - r < 0 && cx + r >= nx && cy + r >= ny {
            return false;
        }
        let mut visit = |x: i64, y: i64| {
            if x >= 0 && y >= 0 && x < nx && y < ny {
                let c = (y * nx + x) as usize;
                for &i in &self.items[self.starts[c] as usize..self.starts[c + 1] as usize] {
                    f(i as usize);
                }
            }
        };
        if r == 0 {
            visit(cx, cy);
            return true;
        }
        for x in cx - r..=cx + r {
            visit(x, cy - r);
            visit(x, cy + r);
        }
        for y in cy - r + 1..cy + r {
            visit(cx - r, y);
            visit(cx + r, y);
        }
        true
    }

    /// A lower bound on the distance from `p` to any sample in rings beyond `r`.
    fn beyond(&self, p: Vec2, cx: i64, cy: i64, r: i64) -> f64 {
        let x0 = self.origin.x + (cx - r) as f64 * self.cell;
        let x1 = self.origin.x + (cx + r + 1) as f64 * self.cell;
        let y0 = self.origin.y + (cy - r) as f64 * self.cell;
        let y1 = self.origin.y + (cy + r + 1) as f64 * self.cell;
        // Distance from p to the outside of the block of cells; zero if p is outside it.
        (p.x - x0)
            .min(x1 - p.x)
            .min(p.y - y0)
            .min(y1 - p.y)
            .max(0.0)
    }

    /// The nearest sample: (index, distance). Ties go to the lower index.
    pub fn nearest(&self, samples: &[Vec2], p: Vec2) -> (usize, f64) {
        let mut best = (usize::MAX, f64::INFINITY);
        let (cx, cy) = self.clamp_cell(p);
        for r in 0.. {
            let inside = self.ring(cx, cy, r, |i| {
                let d = dist(samples[i], p);
                if d < best.1 || (d == best.1 && i < best.0) {
                    best = (i, d);
                }
            });
            if !inside || best.1 <= self.beyond(p, cx, cy, r) {
                break;
            }
        }
        best
    }

    /// The `K` nearest samples, nearest first; ties by lower index. Slots beyond the number
    /// of samples hold `(usize::MAX, inf)`.
    pub fn k_nearest<const K: usize>(&self, samples: &[Vec2], p: Vec2) -> [(usize, f64); K] {
        let mut best = [(usize::MAX, f64::INFINITY); K];
        let (cx, cy) = self.clamp_cell(p);
        for r in 0.. {
            let inside = self.ring(cx, cy, r, |i| {
                let cand = (i, dist(samples[i], p));
                let worse =
                    |a: &(usize, f64), b: &(usize, f64)| a.1 > b.1 || (a.1 == b.1 && a.0 > b.0);
                if K == 0 || worse(&cand, &best[K - 1]) {
                    return;
                }
                let mut j = K - 1;
                while j > 0 && worse(&best[j - 1], &cand) {
                    best[j] = best[j - 1];
                    j -= 1;
                }
                best[j] = cand;
            });
            if !inside || (K > 0 && best[K - 1].1 <= self.beyond(p, cx, cy, r)) {
                break;
            }
        }
        best
    }
}
