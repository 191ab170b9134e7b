//! `mocap watch`: connect to a mocap source and print, once a second, one line per body
//! with its update rate and last position (like `vrpn_print_devices`).

use std::collections::BTreeMap;
use std::time::Duration;

use super::{MocapClient, MocapError};

/// Per-body counters over the current one-second window.
#[derive(Debug, Default)]
struct Seen {
    count: u32,
    last: [f64; 3],
}

/// Formats one report line.
fn line(name: &str, rate_hz: f64, p: [f64; 3]) -> String {
    format!(
        "{name:<20} {rate_hz:7.1} Hz  pos [{:8.3}, {:8.3}, {:8.3}]",
        p[0], p[1], p[2]
    )
}

/// Watches `uri` for `seconds` (forever when `None`), writing a report to `out` every
/// second: one line per body seen since the start, `-` in place of a rate when it went
/// silent.
pub async fn watch(
    uri: &str,
    seconds: Option<f64>,
    out: &mut impl std::io::Write,
) -> Result<(), MocapError> {
    let io = |source| MocapError::Io {
        uri: uri.to_string(),
        source,
    };
    let mut client = MocapClient::connect(uri).await?;
    let start = tokio::time::Instant::now();
    let end = seconds
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map(|s| start + Duration::from_secs_f64(s));
    let mut window_start = start;
    let mut next_report = start + Duration::from_secs(1);
    let mut bodies: BTreeMap<String, Seen> = BTreeMap::new();
    loop {
        let wake = match end {
            Some(e) if e < next_report => e,
            _ => next_report,
        };
        match tokio::time::timeout_at(wake, client.next_frame()).await {
            Ok(Ok(frame)) => {
                for b in frame.bodies {
                    let s = bodies.entry(b.name).or_default();
                    s.count += 1;
                    s.last = b.position;
                }
            }
            Ok(Err(e)) => return Err(e),
            Err(_) => {}
        }
        let now = tokio::time::Instant::now();
        if now >= next_report {
            let secs = now.duration_since(window_start).as_secs_f64().max(1e-3);
            if bodies.is_empty() {
                writeln!(out, "(no bodies)").map_err(io)?;
            }
            for (name, s) in bodies.iter_mut() {
                writeln!(out, "{}", line(name, f64::from(s.count) / secs, s.last)).map_err(io)?;
                s.count = 0;
            }
            let st = client.stats();
            tracing::debug!(packets = st.packets, dropped = st.dropped, "mocap watch");
            out.flush().map_err(io)?;
            window_start = now;
            next_report = now + Duration::from_secs(1);
        }
        if end.is_some_and(|e| now >= e) {
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn line_format() {
        let l = super::line("cf1", 100.04, [1.0, -2.5, 0.25]);
        assert_eq!(
            l,
            "cf1                    100.0 Hz  pos [   1.000,   -2.500,    0.250]"
        );
    }
}
