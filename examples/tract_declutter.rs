//! Which declutter pass breaks the authors' graph, and how fast it runs without it.
use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::optim::Optimizer;

fn main() -> TractResult<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or("../shared/fixtures/policies/dacoop_a_authors.onnx".into());
    let names: Vec<String> = Optimizer::declutter()
        .passes
        .iter()
        .map(|p| format!("{p:?}"))
        .collect();
    println!("declutter passes: {names:?}");
    for skip in std::iter::once(None).chain(names.iter().map(Some)) {
        let mut model = tract_onnx::onnx().model_for_path(&path)?;
        let b: TDim = model.symbols.sym("B").into();
        model.set_input_fact(0, f32::fact([b, 9.into()]).into())?;
        let mut typed = model.into_typed()?;
        let mut opt = Optimizer::declutter();
        opt.passes.retain(|p| Some(&format!("{p:?}")) != skip);
        let r = opt
            .optimize(&mut typed)
            .and_then(|_| typed.optimize())
            .and_then(|_| typed.clone().into_runnable());
        match r {
            Err(e) => println!(
                "without {skip:?}: FAIL {}",
                format!("{e:#}")
                    .replace('\n', " | ")
                    .chars()
                    .take(300)
                    .collect::<String>()
            ),
            Ok(plan) => {
                let mut state = plan.spawn()?;
                let mut line = format!("without {skip:?}: {} nodes;", typed.nodes.len());
                for rows in [1usize, 3, 75] {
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
                    line += &format!(
                        " rows {rows}: {:.1} µs",
                        s.elapsed().as_secs_f64() * 1e6 / n as f64
                    );
                }
                println!("{line}");
            }
        }
    }
    Ok(())
}
