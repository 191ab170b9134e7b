//! Observations as the policy sees them (REFERENCE.md, "Observation of pursuer i").

use crate::geom::{norm, signed_angle_over_pi, Vec2};

use super::LOCAL_OBS;

/// Distance normaliser (mm).
const DIST_SCALE: f64 = 5000.0;

/// Width of one pursuer's observation with `k` neighbours: 5 + 2k.
pub fn obs_width(k: usize) -> usize {
    LOCAL_OBS + 2 * k
}

/// Writes pursuer `i`'s observation into `out` (length `obs_width(n − 1)`).
///
/// `nearest` is the point o for pursuer i (nearest obstacle sample or virtual obstacle),
/// `any_captured` the flag. Teammates are the other pursuers in index order; one at
/// distance ≥ `perception` is written as (2, 0).
#[allow(clippy::too_many_arguments)]
pub fn observe_into(
    i: usize,
    positions: &[Vec2],
    headings: &[Vec2],
    evader: Vec2,
    nearest: Vec2,
    any_captured: bool,
    perception: f64,
    out: &mut [f64],
) {
    let p = positions[i];
    let h = headings[i];
    let to_o = nearest - p;
    let to_e = evader - p;
    // The reference stores the first four entries at float32 precision.
    out[0] = ((norm(to_o) / DIST_SCALE) as f32) as f64;
    out[1] = (signed_angle_over_pi(h, to_o) as f32) as f64;
    out[2] = ((norm(to_e) / DIST_SCALE) as f32) as f64;
    out[3] = (signed_angle_over_pi(h, to_e) as f32) as f64;
    out[4] = if any_captured { 1.0 } else { 0.0 };
    let mut slot = LOCAL_OBS;
    for (j, &q) in positions.iter().enumerate() {
        if j == i {
            continue;
        }
        let v = q - p;
        let d = norm(v);
        if d < perception {
            out[slot] = d / DIST_SCALE;
            out[slot + 1] = signed_angle_over_pi(h, v);
        } else {
            out[slot] = 2.0;
            out[slot + 1] = 0.0;
        }
        slot += 2;
    }
}
