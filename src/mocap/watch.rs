//! `dacoop mocap watch`: bodies and their rates. (Stub: being written.)

use super::MocapError;

/// Prints, every second, one line per body with its rate and last position.
pub async fn watch(
    uri: &str,
    _seconds: Option<f64>,
    _out: &mut impl std::io::Write,
) -> Result<(), MocapError> {
    Err(MocapError::BadUri {
        uri: uri.to_string(),
        why: "not built yet".into(),
    })
}
