//! Bitcraze's `crazyflie-lib` on the link's own transport, for the Crazyflie's log and
//! parameter subsystems (TOC download, log blocks, parameter writes).
//!
//! crazyflie-lib talks to a `crazyflie_link::Connection`, which since crazyflie-link 0.5
//! can wrap any [`ConnectionTrait`]. [`Tap`] is one: what the library sends goes into the
//! link's outbox, beside the setpoints (so one writer owns the transport, `radio://` or
//! `udp://` alike), and the link's reader hands it the packets of the ports it serves. The
//! library never sees the socket or the radio.
//!
//! Bytes from the drone are untrusted, and crazyflie-lib 0.8 indexes some replies without
//! a length check (a short TOC, log-control or log-data packet panics it). [`lib_safe`]
//! drops those before the library sees them; the library also runs in a task of its own,
//! so a panic it still has ends that task, not the gateway (the link then has no fresh
//! report, and says so by the rule in [`super::supervisor`]).

use std::sync::Arc;

use async_trait::async_trait;
use crazyflie_link::{ConnectionStatus, ConnectionTrait, Packet, RadioLinkStatistics};
use tokio::sync::{mpsc, watch, Mutex};

use super::packet::{header, split_header, well_formed};

/// CRTP ports crazyflie-lib reads at connection and for logging (console, parameters,
/// memory, log, platform). Others (link echo, localization...) are not handed to it: it
/// would queue them unread.
pub const LIB_PORTS: [u8; 5] = [0x00, 0x02, 0x04, 0x05, 0x0D];

/// The values of the one log block the link starts: `supervisor.info` (u16) and
/// `pm.vbat` (float), as the firmware's log TOC types them.
pub const LOG_BLOCK_BYTES: usize = 2 + 4;

/// Whether crazyflie-lib 0.8 can take this packet (header + data) without indexing past
/// its end. Only the shapes it reads unchecked are tested; anything else passes.
pub fn lib_safe(bytes: &[u8]) -> bool {
    let Some((&h, d)) = bytes.split_first().filter(|_| well_formed(bytes)) else {
        return false;
    };
    let (port, channel) = split_header(h);
    let cmd = d.first().copied();
    match (port, channel) {
        // TOC (log and param): info is cmd, u16 count, u32 crc; an item is cmd, u16 id,
        // type, "group\0name\0".
        (0x02 | 0x05, 0) => match cmd {
            Some(3) => d.len() >= 7,
            Some(2) => {
                d.len() >= 4
                    && d.get(4..)
                        .is_some_and(|n| n.iter().filter(|b| **b == 0).count() >= 2)
            }
            _ => true,
        },
        // Log control replies: cmd, block id, status.
        (0x05, 1) => d.len() >= 3,
        // Log data: block id, 24-bit timestamp, values. The library slices the values
        // unchecked; the link's only block holds LOG_BLOCK_BYTES of them.
        (0x05, 2) => d.len() >= 4 + LOG_BLOCK_BYTES,
        // Param read replies: u16 id, status, value; misc: cmd, u16 id, ...
        (0x02, 1) | (0x02, 3) => d.len() >= 3,
        // Memory info: count is cmd, n; details are cmd, id, type, u32 size, serial.
        (0x04, 0) => match cmd {
            Some(1) => d.len() >= 2,
            Some(2) => d.len() >= 7,
            _ => true,
        },
        // Platform version replies: cmd, value.
        (0x0D, 1) => d.len() >= 2,
        _ => true,
    }
}

/// The library's end of the link: a `crazyflie_link` connection made of two channels.
pub struct Tap {
    /// Packets from the drone for the library (the link's reader fills it).
    inbox: Mutex<mpsc::Receiver<Vec<u8>>>,
    /// The link's outbox.
    outbox: mpsc::Sender<Vec<u8>>,
    /// The link's shutdown flag.
    stop: watch::Receiver<bool>,
}

impl Tap {
    /// A tap on `outbox`; returns it and the sender the reader feeds.
    pub fn new(
        outbox: mpsc::Sender<Vec<u8>>,
        stop: watch::Receiver<bool>,
    ) -> (Tap, mpsc::Sender<Vec<u8>>) {
        let (tx, rx) = mpsc::channel(256);
        (
            Tap {
                inbox: Mutex::new(rx),
                outbox,
                stop,
            },
            tx,
        )
    }

    /// Wraps the tap in the `Connection` crazyflie-lib takes.
    pub fn into_connection(self) -> crazyflie_link::Connection {
        crazyflie_link::Connection::new(Box::new(self))
    }
}

/// The error the library gets once the link is closed. crazyflie-link has no "closed"
/// error to build from outside; any error ends the library's dispatcher, as a closed link
/// must.
fn closed() -> crazyflie_link::Error {
    crazyflie_link::Error::NotSupported
}

#[async_trait]
impl ConnectionTrait for Tap {
    async fn wait_close(&self) -> String {
        let mut stop = self.stop.clone();
        let _ = stop.wait_for(|s| *s).await;
        "link closed".into()
    }

    async fn close(&self) {}

    async fn status(&self) -> ConnectionStatus {
        if *self.stop.borrow() {
            ConnectionStatus::Disconnected("link closed".into())
        } else {
            ConnectionStatus::Connected
        }
    }

    async fn wait_disconnect(&self) {
        let mut stop = self.stop.clone();
        let _ = stop.wait_for(|s| *s).await;
    }

    async fn send_packet(&self, packet: Packet) -> crazyflie_link::error::Result<()> {
        let mut bytes = vec![header(packet.get_port(), packet.get_channel())];
        bytes.extend_from_slice(packet.get_data());
        if !well_formed(&bytes) || *self.stop.borrow() {
            return Err(crazyflie_link::Error::InvalidData);
        }
        // Waits for room in the outbox (the writer drains it at the transport's pace).
        self.outbox.send(bytes).await.map_err(|_| closed())
    }

    async fn recv_packet(&self) -> crazyflie_link::error::Result<Packet> {
        let bytes = self.inbox.lock().await.recv().await.ok_or_else(closed)?;
        match bytes.split_first() {
            Some((&h, data)) => {
                let (port, channel) = split_header(h);
                Ok(Packet::new(port, channel, data.to_vec()))
            }
            None => Err(crazyflie_link::Error::InvalidData),
        }
    }

    async fn link_statistics(&self) -> Option<RadioLinkStatistics> {
        None
    }
}

/// Where the reader hands the library its packets, while a library session runs.
pub type LibInbox = Arc<std::sync::Mutex<Option<mpsc::Sender<Vec<u8>>>>>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replies_crazyflie_lib_would_index_past_are_refused() {
        // Log TOC info, golden: cmd 3, 3 items, crc 0x11223344, 16 blocks, 128 ops.
        let info = [0x5C, 0x03, 0x03, 0x00, 0x44, 0x33, 0x22, 0x11, 0x10, 0x80];
        assert!(lib_safe(&info));
        assert!(!lib_safe(&info[..6]), "a truncated TOC info");
        // TOC item: cmd 2, id 0, type u16 (2), "supervisor\0info\0".
        let mut item = vec![0x5C, 0x02, 0x00, 0x00, 0x02];
        item.extend_from_slice(b"supervisor\0info\0");
        assert!(lib_safe(&item));
        assert!(!lib_safe(&item[..item.len() - 1]), "a name without its NUL");
        assert!(!lib_safe(&[0x5C, 0x02, 0x00]));
        // Log control: cmd, block, status.
        assert!(lib_safe(&[0x5D, 0x05, 0x00, 0x00]));
        assert!(!lib_safe(&[0x5D, 0x05]));
        // Log data: block, 3 timestamp bytes, the block's u16 and float.
        let data = [
            0x5E, 0x00, 0x01, 0x02, 0x03, 0x1B, 0x00, 0x00, 0x00, 0x80, 0x40,
        ];
        assert!(lib_safe(&data));
        assert!(!lib_safe(&data[..data.len() - 1]), "a value cut short");
        assert!(!lib_safe(&[0x5E, 0x00, 0x01]));
        // Platform protocol version reply.
        assert!(lib_safe(&[0xDD, 0x00, 12]));
        assert!(!lib_safe(&[0xDD, 0x00]));
        // Memory count and details.
        assert!(lib_safe(&[0x4C, 0x01, 0x00]));
        assert!(!lib_safe(&[0x4C, 0x01]));
        assert!(!lib_safe(&[0x4C, 0x02, 0x00, 0x01]));
        // Not a packet at all.
        assert!(!lib_safe(&[]));
        assert!(!lib_safe(&[0u8; 32]));
    }

    #[tokio::test]
    async fn the_tap_carries_packets_both_ways_with_cflibs_header_bits() {
        let (out_tx, mut out_rx) = mpsc::channel(4);
        let (stop_tx, stop_rx) = watch::channel(false);
        let (tap, feed) = Tap::new(out_tx, stop_rx);
        tap.send_packet(Packet::new(0x05, 0, vec![0x03]))
            .await
            .expect("send");
        assert_eq!(out_rx.recv().await, Some(vec![0x5C, 0x03]));
        feed.send(vec![0xDD, 0x00, 12]).await.expect("feed");
        let pk = tap.recv_packet().await.expect("recv");
        assert_eq!(
            (pk.get_port(), pk.get_channel(), pk.get_data().clone()),
            (0x0D, 1, vec![0x00, 12])
        );
        stop_tx.send_replace(true);
        assert!(tap
            .send_packet(Packet::new(0x05, 0, vec![3]))
            .await
            .is_err());
        assert!(matches!(
            tap.status().await,
            ConnectionStatus::Disconnected(_)
        ));
    }
}
