//! The Crazyradio transport, through the `crazyflie-link` crate.
//!
//! Only whole, checked byte packets cross this edge: outgoing bytes are split into
//! header and data before building a `crazyflie_link::Packet` (its `From<Vec<u8>>`
//! panics on an empty vector, so it is never used).

use std::time::Duration;

use super::super::LinkError;
use super::packet::{split_header, well_formed};

/// How long opening the radio may take before we give up.
const OPEN_TIMEOUT: Duration = Duration::from_secs(5);

/// An open Crazyradio link to one Crazyflie.
pub struct Radio {
    // Keeps the radio context (and the USB dongle) alive as long as the connection.
    _ctx: crazyflie_link::LinkContext,
    conn: crazyflie_link::Connection,
}

impl Radio {
    /// Opens `radio://DONGLE/CHANNEL/RATE/ADDRESS`; fails cleanly without a dongle.
    pub async fn open(uri: &str) -> Result<Radio, LinkError> {
        // Without USB, crazyflie-link's radio thread panics (rusb cannot init a context)
        // and the open unwraps a dead channel: run it in its own task so a panic becomes
        // an error here instead of taking the caller down.
        let owned = uri.to_string();
        let opening = tokio::spawn(async move {
            let ctx = crazyflie_link::LinkContext::new();
            let r = ctx.open_link(&owned).await;
            (ctx, r)
        });
        let closed = |why: String| LinkError::Closed {
            uri: uri.to_string(),
            why,
        };
        let (ctx, conn) = match tokio::time::timeout(OPEN_TIMEOUT, opening).await {
            Ok(Ok((ctx, Ok(c)))) => (ctx, c),
            Ok(Ok((_, Err(e)))) => {
                return Err(closed(format!(
                    "cannot open the Crazyradio link (is a Crazyradio plugged in?): {e}"
                )))
            }
            Ok(Err(e)) => {
                return Err(closed(format!(
                "no usable Crazyradio (USB unavailable or no dongle): the radio driver failed: {e}"
            )))
            }
            Err(_) => {
                return Err(closed(format!(
                    "opening the Crazyradio link timed out after {OPEN_TIMEOUT:?}"
                )))
            }
        };
        Ok(Radio { _ctx: ctx, conn })
    }

    /// Sends one CRTP packet (header + data); malformed buffers are refused.
    pub async fn send(&self, bytes: &[u8]) -> Result<(), String> {
        let Some((&h, data)) = bytes.split_first().filter(|_| well_formed(bytes)) else {
            return Err(format!(
                "refusing to send a {}-byte CRTP packet",
                bytes.len()
            ));
        };
        let (port, channel) = split_header(h);
        let pk = crazyflie_link::Packet::new(port, channel, data.to_vec());
        self.conn.send_packet(pk).await.map_err(|e| e.to_string())
    }

    /// Receives one CRTP packet as bytes (header + data).
    pub async fn recv(&self) -> Result<Vec<u8>, String> {
        let pk = self.conn.recv_packet().await.map_err(|e| e.to_string())?;
        Ok(Vec::from(pk))
    }

    /// Closes the radio connection.
    pub async fn close(&self) {
        self.conn.close().await;
    }
}
