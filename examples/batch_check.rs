use dacoop::policy::OnnxPolicy;
fn main() {
    let m = OnnxPolicy::load("../shared/fixtures/policies/dacoop_a_authors.onnx").unwrap();
    let mut s = 1u64;
    let mut obs = vec![];
    for _ in 0..300 * 9 {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        obs.push(((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0);
    }
    let (qb, ab) = m.infer(2, &obs).unwrap();
    let mut maxd = 0f32;
    let mut flips = 0;
    for r in 0..300 {
        let (q1, a1) = m.infer(2, &obs[r * 9..(r + 1) * 9]).unwrap();
        for j in 0..24 {
            maxd = maxd.max((q1[j] - qb[r * 24 + j]).abs());
        }
        for j in 0..2 {
            maxd = maxd.max((a1[j] - ab[r * 2 + j]).abs());
        }
        let am = |q: &[f32]| {
            let mut b = 0;
            for i in 0..24 {
                if q[i] > q[b] {
                    b = i
                }
            }
            b
        };
        if am(&q1) != am(&qb[r * 24..(r + 1) * 24]) {
            flips += 1;
        }
    }
    println!("max diff batch vs single: {maxd:e}, argmax flips {flips}");
}
