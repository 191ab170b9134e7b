//! Which tract optimisation paths load the authors' model, and how fast each runs.
use std::time::Instant;
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or("../shared/fixtures/policies/dacoop_a_authors.onnx".into());
    for batch in [None, Some(1usize), Some(3), Some(75)] {
        let mut model = tract_onnx::onnx().model_for_path(&path)?;
        let b: TDim = match batch {
            Some(b) => (b as i64).into(),
            None => model.symbols.sym("B").into(),
        };
        model.set_input_fact(0, f32::fact([b, 9.into()]).into())?;
        let typed = model.into_typed()?;
        for how in ["full", "codegen", "none"] {
            let m = typed.clone();
            let r = match how {
                "full" => m.into_optimized(),
                "codegen" => {
                    let mut m = m;
                    m.optimize().map(|_| m)
                }
                _ => Ok(m),
            };
            match r.and_then(|m| m.into_runnable()) {
                Err(e) => println!(
                    "batch {batch:?} {how}: FAIL {}",
                    format!("{e}").lines().next().unwrap_or("")
                ),
                Ok(plan) => {
                    let mut state = plan.spawn()?;
                    for rows in [1usize, 3, 75] {
                        if let Some(b) = batch {
                            if b != rows {
                                continue;
                            }
                        }
                        let data: Vec<f32> = (0..rows * 9).map(|i| (i % 7) as f32 / 7.0).collect();
                        let t = Tensor::from_shape(&[rows, 9], &data)?;
                        for _ in 0..200 {
                            state.run(tvec![t.clone().into()])?;
                        }
                        let n = 3000;
                        let s = Instant::now();
                        for _ in 0..n {
                            state.run(tvec![t.clone().into()])?;
                        }
                        let us = s.elapsed().as_secs_f64() * 1e6 / n as f64;
                        println!(
                            "batch {batch:?} {how}: rows {rows}: {us:.1} µs/call, {:.2} µs/row",
                            us / rows as f64
                        );
                    }
                }
            }
        }
    }
    Ok(())
}
