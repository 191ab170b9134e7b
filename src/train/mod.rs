//! DACOOP-A training (REFERENCE.md, "Training"): the attention Q-network and its learner
//! (D3QN with double-Q targets, the dueling head, the KL regulariser against the target
//! network), on candle with autodiff.
//!
//! Owns: the network's training-side definition, the loss and optimiser. Must not touch:
//! the environment (`pursuit`), inference at run time (`policy`, which loads the exported
//! ONNX).

pub mod net;
