//! A uniform grid over the sample points, for exact nearest and k-nearest queries without
//! scanning every sample.
//!
//! Each cell also keeps, in index order, every sample that can be the nearest (or among
//! the [`CANDIDATE_K`] nearest) to some point of the cell, listed on the cell's first
//! query: a query inside the grid scans only those, with the same comparisons as a scan
//! of every sample, so it returns what that scan returns, ties included. A query outside
//! every cell searches rings of cells outwards instead.

use crate::geom::{dist, Vec2};

/// The most neighbours a query may ask for and still use the per-cell candidate lists.
pub const CANDIDATE_K: usize = 10;

/// Per cell, a list of sample indices, made on the first query in the cell (a lab's arena
/// is queried in few of its cells; a validation run in the same ones over and over).
type Lazy = Vec<std::sync::OnceLock<Box<[u32]>>>;

/// Buckets of sample indices on a regular grid (compressed rows: `starts[c]..starts[c+1]`
/// indexes `items` for cell `c`), and per cell the candidates of its queries.
#[derive(Debug, Clone)]
pub struct SampleGrid {
    origin: Vec2,
    cell: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
    /// Per cell: the samples that can be nearest to a point of it.
    nearest1: Lazy,
    /// Per cell: the samples that can be among the `CANDIDATE_K` nearest to a point of it.
    nearest_k: Lazy,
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
        let lazy = || (0..nx * ny).map(|_| std::sync::OnceLock::new()).collect();
        SampleGrid {
            origin: lo,
            cell,
            nx,
            ny,
            starts,
            items,
            nearest1: lazy(),
            nearest_k: lazy(),
        }
    }

    /// Every sample within `reach + half the cell's diagonal` of some point of cell `c`, in
    /// index order, where `reach` is the distance from the cell's centre to its k-th
    /// nearest sample: that bounds the k-th nearest distance from any point of the cell,
    /// so every sample a query there could return (or tie with) is listed.
    fn candidates(&self, samples: &[Vec2], c: usize, k: usize) -> Box<[u32]> {
        let (cx, cy) = (c % self.nx, c / self.nx);
        let lo = self.origin + Vec2::new(cx as f64, cy as f64) * self.cell;
        let hi = lo + Vec2::new(self.cell, self.cell);
        let centre = (lo + hi) / 2.0;
        // Two passes over the samples, not a ring search: in an open hall most cells are
        // empty and the nearest wall metres away, where rings of cells cost far more.
        let mut nearest = vec![f64::INFINITY; k.max(1)];
        for q in samples {
            let d = dist(*q, centre);
            if d < nearest[nearest.len() - 1] {
                let at = nearest.partition_point(|x| *x <= d);
                nearest.insert(at, d);
                nearest.pop();
            }
        }
        let reach = nearest[nearest.len() - 1];
        // Rounding slack: generous against f64 error on millimetres, tiny against the
        // sample spacing.
        let r = (reach + self.cell * std::f64::consts::FRAC_1_SQRT_2) * (1.0 + 1e-9) + 1e-6;
        let row: Vec<u32> = (0..samples.len() as u32)
            .filter(|&i| {
                let q = samples[i as usize];
                let near = Vec2::new(q.x.clamp(lo.x, hi.x), q.y.clamp(lo.y, hi.y));
                !r.is_finite() || dist(near, q) <= r
            })
            .collect();
        row.into_boxed_slice()
    }

    /// The cell whose square holds `p`, if any.
    fn cell_of(&self, p: Vec2) -> Option<usize> {
        let fx = ((p.x - self.origin.x) / self.cell).floor();
        let fy = ((p.y - self.origin.y) / self.cell).floor();
        let inside = |f: f64, n: usize| f >= 0.0 && f < n as f64;
        (inside(fx, self.nx) && inside(fy, self.ny)).then(|| fy as usize * self.nx + fx as usize)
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
        let Some(c) = self.cell_of(p) else {
            return self.ring_nearest(samples, p);
        };
        let mut best = (usize::MAX, f64::INFINITY);
        // Squared distances first: one clearly beyond the best cannot have a smaller or
        // equal root, so only near-ties pay for the root and the exact comparison.
        let mut bound = f64::INFINITY;
        let row = self.nearest1[c].get_or_init(|| self.candidates(samples, c, 1));
        for &i in row.iter() {
            let i = i as usize;
            let v = samples[i] - p;
            let d2 = v.x * v.x + v.y * v.y;
            if d2 > bound {
                continue;
            }
            let d = d2.sqrt();
            if d < best.1 || (d == best.1 && i < best.0) {
                best = (i, d);
                bound = d2 * (1.0 + 1e-12);
            }
        }
        best
    }

    /// [`SampleGrid::nearest`] by searching rings of cells outwards from `p`'s.
    fn ring_nearest(&self, samples: &[Vec2], p: Vec2) -> (usize, f64) {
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
        let Some(c) = self.cell_of(p).filter(|_| K <= CANDIDATE_K) else {
            return self.ring_k_nearest::<K>(samples, p);
        };
        let mut best = [(usize::MAX, f64::INFINITY); K];
        let row = self.nearest_k[c].get_or_init(|| self.candidates(samples, c, CANDIDATE_K));
        for &i in row.iter() {
            insert(&mut best, (i as usize, dist(samples[i as usize], p)));
        }
        best
    }

    /// [`SampleGrid::k_nearest`] by searching rings of cells outwards from `p`'s.
    fn ring_k_nearest<const K: usize>(&self, samples: &[Vec2], p: Vec2) -> [(usize, f64); K] {
        let mut best = [(usize::MAX, f64::INFINITY); K];
        let (cx, cy) = self.clamp_cell(p);
        for r in 0.. {
            let inside = self.ring(cx, cy, r, |i| insert(&mut best, (i, dist(samples[i], p))));
            if !inside || (K > 0 && best[K - 1].1 <= self.beyond(p, cx, cy, r)) {
                break;
            }
        }
        best
    }
}

/// Puts `cand` into `best` (sorted, nearest first, ties by lower index) if it belongs there.
fn insert<const K: usize>(best: &mut [(usize, f64); K], cand: (usize, f64)) {
    let worse = |a: &(usize, f64), b: &(usize, f64)| a.1 > b.1 || (a.1 == b.1 && a.0 > b.0);
    if K == 0 || worse(&cand, &best[K - 1]) {
        return;
    }
    let mut j = K - 1;
    while j > 0 && worse(&best[j - 1], &cand) {
        best[j] = best[j - 1];
        j -= 1;
    }
    best[j] = cand;
}
