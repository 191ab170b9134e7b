//! What a concrete batch buys over a symbolic one, per row count, and whether the two give
//! the same bits (`policy::onnx::CONCRETE_MIN_ROWS` rests on this).
//!
//! `cargo run --release --example tract_batch [MODEL]`
use std::sync::Arc;
use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::optim::Optimizer;

/// The path `OnnxPolicy` takes for the authors' graph: declutter without
/// ConcatThenEinsum, then codegen.
fn prepare(model: &InferenceModel, batch: Option<usize>) -> TractResult<Arc<TypedSimplePlan>> {
    let mut model = model.clone();
    let b: TDim = match batch {
        Some(b) => (b as i64).into(),
        None => model.symbols.sym("batch").into(),
    };
    model.set_input_fact(0, f32::fact([b, 9.into()]).into())?;
    let mut typed = model.into_typed()?;
    let mut declutter = Optimizer::declutter();
    declutter
        .passes
        .retain(|p| !format!("{p:?}").starts_with("ConcatThenEinsum"));
    declutter.optimize(&mut typed)?;
    typed.optimize()?;
    typed.into_runnable()
}

fn micros_per_call(state: &mut TypedSimpleState, t: &Tensor) -> TractResult<f64> {
    for _ in 0..200 {
        state.run(tvec![t.clone().into()])?;
    }
    let n = 2000;
    let s = Instant::now();
    for _ in 0..n {
        state.run(tvec![t.clone().into()])?;
    }
    Ok(s.elapsed().as_secs_f64() * 1e6 / n as f64)
}

fn q(state: &mut TypedSimpleState, t: &Tensor) -> TractResult<Vec<f32>> {
    let out = state.run(tvec![t.clone().into()])?;
    Ok(out[0].try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
}

fn main() -> TractResult<()> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or("../shared/fixtures/policies/dacoop_a_authors.onnx".into());
    let model = tract_onnx::onnx().model_for_path(&path)?;
    let data: Vec<f32> = (0..128 * 9)
        .map(|i| ((i * 37) % 11) as f32 / 11.0 - 0.4)
        .collect();
    let mut symbolic = prepare(&model, None)?.spawn()?;
    for rows in [1usize, 3, 16, 30, 31, 32, 48, 64, 96, 128] {
        let t = Tensor::from_shape(&[rows, 9], &data[..rows * 9])?;
        let start = Instant::now();
        let mut concrete = prepare(&model, Some(rows))?.spawn()?;
        let prep_ms = start.elapsed().as_secs_f64() * 1e3;
        let same = q(&mut concrete, &t)? == q(&mut symbolic, &t)?;
        println!(
            "rows {rows:3}: concrete {:6.1} µs, symbolic {:6.1} µs a call; concrete plan prepared in {prep_ms:.1} ms; same bits: {same}",
            micros_per_call(&mut concrete, &t)?,
            micros_per_call(&mut symbolic, &t)?,
        );
    }
    Ok(())
}
