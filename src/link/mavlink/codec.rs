//! MAVLink framing on byte buffers: encoding our messages and decoding whatever arrives,
//! counting and dropping what is malformed. Pure: no sockets, no clocks.
//!
//! UDP delivers whole datagrams ([`decode_datagram`]); serial delivers a byte stream
//! ([`Decoder`]). Both share the same frame scanner, which never panics on input: every
//! index is length-checked and bad frames become [`DecodeError`] values.

use ::mavlink::dialects::common::{MavMessage, PositionTargetTypemask};
use ::mavlink::{MavHeader, MavlinkVersion, Message};

/// The crate's common-dialect message type, re-exported for the link and the simulator.
pub use ::mavlink::dialects::common;

/// SET_POSITION_TARGET_LOCAL_NED type_mask for PX4 offboard velocity + yaw: ignore
/// position, acceleration and yaw rate.
pub const TYPE_MASK_VELOCITY_YAW: u16 = 0x09C7;
/// SET_POSITION_TARGET_LOCAL_NED type_mask for ArduPilot velocity only: also ignore yaw.
pub const TYPE_MASK_VELOCITY_ONLY: u16 = 0x0DC7;
/// Bits of the type_mask that, when set, mean "ignore vx, vy, vz".
pub const TYPE_MASK_IGNORE_VELOCITY: u16 = 0x0038;

/// Datagrams longer than this are not MAVLink traffic we accept (a full v2 frame is at
/// most 280 bytes; autopilots batch a few per datagram, within one MTU).
pub const MAX_DATAGRAM: usize = 4096;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
/// Header length including the start byte.
const HDR_V1: usize = 6;
const HDR_V2: usize = 10;
const SIGNATURE_LEN: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;

/// One decoded frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub header: MavHeader,
    pub msg: MavMessage,
}

/// Why bytes were dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{bytes} bytes of garbage before a frame start")]
    Garbage { bytes: usize },
    #[error("empty datagram")]
    Empty,
    #[error("datagram of {len} bytes is larger than {MAX_DATAGRAM}")]
    Oversized { len: usize },
    #[error("truncated frame: {have} of {need} bytes")]
    Truncated { have: usize, need: usize },
    #[error("frame with unsupported incompatibility flags {flags:#04x}")]
    BadFlags { flags: u8 },
    #[error("message id {msgid} is not in the common dialect")]
    UnknownMessage { msgid: u32 },
    #[error("bad CRC on message id {msgid}")]
    BadCrc { msgid: u32 },
    #[error("message id {msgid} payload does not parse: {why}")]
    BadPayload { msgid: u32, why: String },
}

/// The outcome of scanning the front of a buffer. Short-lived, so the size difference
/// between its variants does not matter.
#[allow(clippy::large_enum_variant)]
enum Scan {
    /// Need more bytes (the frame so far is `have` of `need`).
    Incomplete { have: usize, need: usize },
    /// Consumed `used` bytes producing this.
    Done {
        used: usize,
        item: Result<Frame, DecodeError>,
    },
}

fn scan(buf: &[u8]) -> Scan {
    let Some(start) = buf.iter().position(|&b| b == STX_V1 || b == STX_V2) else {
        return Scan::Done {
            used: buf.len(),
            item: Err(DecodeError::Garbage { bytes: buf.len() }),
        };
    };
    if start > 0 {
        return Scan::Done {
            used: start,
            item: Err(DecodeError::Garbage { bytes: start }),
        };
    }
    let v2 = buf.first() == Some(&STX_V2);
    let hdr = if v2 { HDR_V2 } else { HDR_V1 };
    if buf.len() < hdr {
        return Scan::Incomplete {
            have: buf.len(),
            need: hdr,
        };
    }
    let len = usize::from(buf[1]);
    let flags = if v2 { buf[2] } else { 0 };
    if flags & !IFLAG_SIGNED != 0 {
        // Unknown incompatibility flags: we must not parse it; resync after the start byte.
        return Scan::Done {
            used: 1,
            item: Err(DecodeError::BadFlags { flags }),
        };
    }
    let sig = if flags & IFLAG_SIGNED != 0 {
        SIGNATURE_LEN
    } else {
        0
    };
    let total = hdr + len + 2 + sig;
    if buf.len() < total {
        return Scan::Incomplete {
            have: buf.len(),
            need: total,
        };
    }
    let (seq, sys, comp, msgid) = if v2 {
        (
            buf[4],
            buf[5],
            buf[6],
            u32::from(buf[7]) | u32::from(buf[8]) << 8 | u32::from(buf[9]) << 16,
        )
    } else {
        (buf[2], buf[3], buf[4], u32::from(buf[5]))
    };
    if MavMessage::default_message_from_id(msgid).is_none() {
        return Scan::Done {
            used: total,
            item: Err(DecodeError::UnknownMessage { msgid }),
        };
    }
    let crc_at = hdr + len;
    let want = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    let got = ::mavlink::calculate_crc(&buf[1..crc_at], MavMessage::extra_crc(msgid));
    if want != got {
        // Possibly a start byte inside garbage: resync one byte on.
        return Scan::Done {
            used: 1,
            item: Err(DecodeError::BadCrc { msgid }),
        };
    }
    let version = if v2 {
        MavlinkVersion::V2
    } else {
        MavlinkVersion::V1
    };
    let item = MavMessage::parse(version, msgid, &buf[hdr..crc_at])
        .map(|msg| Frame {
            header: MavHeader {
                system_id: sys.into(),
                component_id: comp,
                sequence: seq,
            },
            msg,
        })
        .map_err(|e| DecodeError::BadPayload {
            msgid,
            why: e.to_string(),
        });
    Scan::Done { used: total, item }
}

/// What one datagram held.
#[derive(Debug, Default)]
pub struct Datagram {
    pub frames: Vec<Frame>,
    /// Each malformed stretch, in order; each counts as one dropped packet.
    pub errors: Vec<DecodeError>,
}

/// Decodes every frame of one UDP datagram. Never panics.
pub fn decode_datagram(bytes: &[u8]) -> Datagram {
    let mut out = Datagram::default();
    if bytes.is_empty() {
        out.errors.push(DecodeError::Empty);
        return out;
    }
    if bytes.len() > MAX_DATAGRAM {
        out.errors.push(DecodeError::Oversized { len: bytes.len() });
        return out;
    }
    let mut rest = bytes;
    while !rest.is_empty() {
        match scan(rest) {
            Scan::Incomplete { have, need } => {
                out.errors.push(DecodeError::Truncated { have, need });
                break;
            }
            Scan::Done { used, item } => {
                match item {
                    Ok(f) => out.frames.push(f),
                    Err(e) => push_error(&mut out.errors, e),
                }
                rest = rest.get(used.max(1)..).unwrap_or(&[]);
            }
        }
    }
    out
}

/// Merges consecutive resync errors (bad CRC one byte on, then garbage) into one drop, so
/// one corrupted frame counts once.
fn push_error(errors: &mut Vec<DecodeError>, e: DecodeError) {
    if let (
        Some(DecodeError::BadCrc { .. } | DecodeError::BadFlags { .. }),
        DecodeError::Garbage { .. },
    ) = (errors.last(), &e)
    {
        return;
    }
    errors.push(e);
}

/// A stream decoder for serial links: push bytes, pull frames.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }
    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }
    /// The next frame or error, or None until more bytes arrive.
    pub fn next_frame(&mut self) -> Option<Result<Frame, DecodeError>> {
        if self.buf.is_empty() {
            return None;
        }
        match scan(&self.buf) {
            Scan::Incomplete { .. } => None,
            Scan::Done { used, item } => {
                self.buf.drain(..used.clamp(1, self.buf.len()));
                Some(item)
            }
        }
    }
}

/// Encodes a MAVLink 2 frame.
pub fn encode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    // Writing to a Vec cannot fail; a failure would only drop this one frame.
    if let Err(e) = ::mavlink::write_v2_msg(&mut out, header, msg) {
        tracing::warn!(error = %e, "could not encode a MAVLink frame");
        out.clear();
    }
    out
}

/// Whether a type_mask word is the one named, as bitflags (for readers of the sim).
pub fn type_mask_bits(mask: PositionTargetTypemask) -> u16 {
    mask.bits()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::Arena3;
    use ::mavlink::dialects::common::*;
    use rand::{Rng, SeedableRng};

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("test hex"))
            .collect()
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn gcs(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: seq,
        }
    }

    #[test]
    fn type_masks_ignore_exactly_what_they_should() {
        use PositionTargetTypemask as T;
        let pos = T::POSITION_TARGET_TYPEMASK_X_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Y_IGNORE
            | T::POSITION_TARGET_TYPEMASK_Z_IGNORE;
        let acc = T::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE;
        let px4 = pos | acc | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
        assert_eq!(type_mask_bits(px4), TYPE_MASK_VELOCITY_YAW);
        let ardu = px4 | T::POSITION_TARGET_TYPEMASK_YAW_IGNORE;
        assert_eq!(type_mask_bits(ardu), TYPE_MASK_VELOCITY_ONLY);
        assert_eq!(TYPE_MASK_VELOCITY_YAW & TYPE_MASK_IGNORE_VELOCITY, 0);
    }

    #[test]
    fn arena_velocity_maps_to_ned_north_east_down() {
        let v = Arena3::new(0.5, -0.25, 0.1).to_ned();
        assert_eq!((v.n, v.e, v.d), (-0.25, 0.5, -0.1));
    }

    #[test]
    fn heartbeat_bytes_match_pymavlink() {
        // pymavlink 2.4.50, dialects.v20.common, srcSystem 255, srcComponent 190, seq 0:
        // heartbeat_encode(6, 8, 0, 0, 4, 3).pack(mav).hex()
        let want = hex("fd09000000ffbe0000000000000006080004033d48");
        assert_eq!(encode(gcs(0), &heartbeat()), want);
    }

    #[test]
    fn setpoint_bytes_match_pymavlink_and_decode_back() {
        // pymavlink: set_position_target_local_ned_encode(1234, 1, 1, 1, 0x09C7, 0, 0, 0,
        // -0.25, 0.5, -0.1, 0, 0, 0, 1.5707964, 0), seq 7.
        let want = hex(concat!(
            "fd35000007ffbe540000d2040000000000000000000000000000000080be0000003fcdcc",
            "ccbd000000000000000000000000db0fc93f00000000c70901010108c2"
        ));
        let msg = MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: 1234,
            vx: -0.25,
            vy: 0.5,
            vz: -0.1,
            yaw: 1.5707964,
            type_mask: PositionTargetTypemask::from_bits_retain(TYPE_MASK_VELOCITY_YAW),
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        });
        assert_eq!(encode(gcs(7), &msg), want);
        let d = decode_datagram(&want);
        assert!(d.errors.is_empty(), "{:?}", d.errors);
        match &d.frames[..] {
            [Frame {
                header,
                msg: MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp),
            }] => {
                assert_eq!((header.system_id, header.sequence), (255, 7));
                assert_eq!(sp.type_mask.bits(), 0x09C7);
                assert_eq!((sp.vx, sp.vy, sp.vz), (-0.25, 0.5, -0.1));
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn several_frames_in_one_datagram_and_garbage_between_them() {
        let mut bytes = encode(gcs(1), &heartbeat());
        bytes.extend_from_slice(b"hello");
        bytes.extend(encode(gcs(2), &heartbeat()));
        let d = decode_datagram(&bytes);
        assert_eq!(d.frames.len(), 2);
        assert_eq!(d.errors, vec![DecodeError::Garbage { bytes: 5 }]);
    }

    #[test]
    fn every_prefix_of_a_valid_frame_is_dropped_not_parsed() {
        let frame = encode(gcs(3), &heartbeat());
        for n in 0..frame.len() {
            let d = decode_datagram(&frame[..n]);
            assert!(d.frames.is_empty(), "prefix {n}");
            assert!(!d.errors.is_empty(), "prefix {n} not counted");
        }
        assert_eq!(decode_datagram(&frame).frames.len(), 1);
    }

    #[test]
    fn a_flipped_bit_anywhere_is_dropped() {
        let frame = encode(gcs(3), &heartbeat());
        for i in 0..frame.len() {
            for bit in 0..8 {
                let mut f = frame.clone();
                f[i] ^= 1 << bit;
                let d = decode_datagram(&f);
                // A flip in the sequence/system/component bytes is still caught by the CRC.
                assert!(d.frames.is_empty(), "byte {i} bit {bit} accepted");
                assert!(!d.errors.is_empty());
            }
        }
    }

    #[test]
    fn oversized_and_empty_datagrams_are_dropped() {
        let big = vec![0xFDu8; MAX_DATAGRAM + 1];
        assert!(matches!(
            decode_datagram(&big).errors[..],
            [DecodeError::Oversized { .. }]
        ));
        assert_eq!(decode_datagram(&[]).errors, vec![DecodeError::Empty]);
        // A v2 start byte claiming 255 bytes of payload with nothing behind it.
        let d = decode_datagram(&[0xFD, 0xFF, 0, 0, 0, 1, 1, 0, 0, 0]);
        assert!(d.frames.is_empty() && !d.errors.is_empty());
    }

    #[test]
    fn thousands_of_seeded_random_buffers_never_panic_and_are_counted() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0x5eed);
        let valid = encode(gcs(9), &heartbeat());
        let mut stream = Decoder::new();
        for i in 0..5000 {
            let len = rng.random_range(0..600);
            let mut buf: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            // Sprinkle start bytes and pieces of real frames to reach deeper paths.
            if i % 3 == 0 && !buf.is_empty() {
                let at = rng.random_range(0..buf.len());
                buf[at] = if i % 2 == 0 { 0xFD } else { 0xFE };
            }
            if i % 5 == 0 {
                let cut = rng.random_range(0..valid.len());
                buf.extend_from_slice(&valid[..cut]);
            }
            let d = decode_datagram(&buf);
            assert!(
                !d.errors.is_empty() || !d.frames.is_empty(),
                "buffer {i} neither decoded nor counted"
            );
            stream.push(&buf);
            while stream.next_frame().is_some() {}
        }
        // The stream decoder resynchronises: a valid frame after all that garbage decodes.
        stream.push(&[0u8; 300]);
        while stream.next_frame().is_some() {}
        stream.push(&valid);
        let mut ok = 0;
        while let Some(r) = stream.next_frame() {
            ok += usize::from(r.is_ok());
        }
        assert_eq!(ok, 1);
    }

    #[test]
    fn stream_decoder_reassembles_frames_split_anywhere() {
        let mut bytes = encode(gcs(1), &heartbeat());
        bytes.extend(encode(gcs(2), &heartbeat()));
        for split in 0..bytes.len() {
            let mut d = Decoder::new();
            d.push(&bytes[..split]);
            let mut n = 0;
            while let Some(r) = d.next_frame() {
                assert!(r.is_ok(), "split {split}: {r:?}");
                n += 1;
            }
            d.push(&bytes[split..]);
            while let Some(r) = d.next_frame() {
                assert!(r.is_ok(), "split {split}: {r:?}");
                n += 1;
            }
            assert_eq!(n, 2, "split {split}");
        }
    }
}
