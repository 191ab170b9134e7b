//! A uniform grid over the sample points, for exact nearest and k-nearest queries without
//! scanning every sample.
//!
//! Each cell also keeps every sample that can be among the [`CANDIDATE_K`] nearest to some
//! point of the cell, listed on the cell's first query and ordered by their least distance
//! to the cell. A query inside the grid scans that list until the least distance passes
//! the worst it keeps, with the same comparisons as a scan of every sample, so it returns
//! what that scan returns, ties included (the answer is the least by distance, then
//! index, whatever the order of the scan). A query outside every cell searches rings of
//! cells outwards instead.

use crate::geom::{dist, Vec2};

/// The most neighbours a query may ask for and still use the per-cell candidate lists.
pub const CANDIDATE_K: usize = 10;

/// Per cell, its candidates, made on the first query in the cell (a lab's arena is
/// queried in few of its cells; a validation run in the same ones over and over).
type Lazy = Vec<std::sync::OnceLock<Box<[Candidate]>>>;

/// A sample that can be among the nearest to a point of a cell: its index, and a lower
/// bound on its distance from any point of the cell (rounded down to f32: 8 bytes an entry).
#[derive(Debug, Clone, Copy)]
struct Candidate {
    floor: f32,
    index: u32,
}

/// Rounding slack on distance bounds: generous against f64 error on millimetres, tiny
/// against the sample spacing.
fn slack(d: f64) -> f64 {
    d * (1.0 + 1e-9) + 1e-6
}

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
    /// Per cell: the samples that can be among the `CANDIDATE_K` nearest to a point of it.
    lists: Lazy,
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
            lists: (0..nx * ny).map(|_| std::sync::OnceLock::new()).collect(),
        }
    }

    /// Every sample within `reach + half the cell's diagonal` of some point of cell `c`,
    /// least distance first, where `reach` is the distance from the cell's centre to its
    /// `CANDIDATE_K`-th nearest sample: that bounds the k-th nearest distance from any
    /// point of the cell, so every sample a query there could return (or tie with) is
    /// listed.
    fn candidates(&self, samples: &[Vec2], c: usize) -> Box<[Candidate]> {
        let (cx, cy) = (c % self.nx, c / self.nx);
        let lo = self.origin + Vec2::new(cx as f64, cy as f64) * self.cell;
        let hi = lo + Vec2::new(self.cell, self.cell);
        let centre = (lo + hi) / 2.0;
        // Two passes over the samples, not a ring search: in an open hall most cells are
        // empty and the nearest wall metres away, where rings of cells cost far more.
        let mut nearest = [f64::INFINITY; CANDIDATE_K];
        for q in samples {
            let d = dist(*q, centre);
            if d < nearest[CANDIDATE_K - 1] {
                let at = nearest.partition_point(|x| *x <= d);
                nearest.copy_within(at..CANDIDATE_K - 1, at + 1);
                nearest[at] = d;
            }
        }
        let r = slack(nearest[CANDIDATE_K - 1] + self.cell * std::f64::consts::FRAC_1_SQRT_2);
        let mut row: Vec<Candidate> = samples
            .iter()
            .enumerate()
            .filter_map(|(i, q)| {
                let near = Vec2::new(q.x.clamp(lo.x, hi.x), q.y.clamp(lo.y, hi.y));
                let d = dist(near, *q);
                (!r.is_finite() || d <= r).then(|| {
                    let mut floor = d as f32;
                    if floor as f64 > d {
                        floor = floor.next_down();
                    }
                    Candidate {
                        floor,
                        index: i as u32,
                    }
                })
            })
            .collect();
        row.sort_by(|a, b| a.floor.total_cmp(&b.floor).then(a.index.cmp(&b.index)));
        row.into_boxed_slice()
    }

    /// The candidates of cell `c`, made on first use.
    fn list(&self, samples: &[Vec2], c: usize) -> &[Candidate] {
        self.lists[c].get_or_init(|| self.candidates(samples, c))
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
        let (mut bound, mut stop) = (f64::INFINITY, f64::INFINITY);
        for cand in self.list(samples, c) {
            if cand.floor as f64 > stop {
                break;
            }
            let i = cand.index as usize;
            let v = samples[i] - p;
            let d2 = v.x * v.x + v.y * v.y;
            if d2 > bound {
                continue;
            }
            let d = d2.sqrt();
            if d < best.1 || (d == best.1 && i < best.0) {
                best = (i, d);
                bound = d2 * (1.0 + 1e-12);
                stop = slack(d);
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
        if K == 0 {
            return best;
        }
        for cand in self.list(samples, c) {
            if cand.floor as f64 > slack(best[K - 1].1) {
                break;
            }
            let i = cand.index as usize;
            insert(&mut best, (i, dist(samples[i], p)));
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
