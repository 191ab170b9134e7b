//! The VRPN wire format on byte slices: the 24-byte cookie, the 24-byte message header,
//! sender/type/UDP descriptions and `vrpn_Tracker Pos_Quat` reports. No sockets here.
//!
//! Everything is big-endian; payloads are zero-padded to a multiple of 8 bytes.

use crate::mocap::WireError;

/// Length of the cookie both sides send once connected.
pub const COOKIE_LEN: usize = 24;
/// The magic at the start of the cookie (`vrpn: ver. 07.35`).
pub const MAGIC: &[u8; 16] = b"vrpn: ver. 07.35";
/// Bytes of the magic that must match (any 07.xx interoperates).
const MAGIC_MAJOR: &[u8] = b"vrpn: ver. 07.";
/// Length of a message header.
pub const HEADER_LEN: usize = 24;
/// Hard cap on one message (header plus payload).
pub const MAX_MESSAGE: usize = 64 * 1024;
/// Hard cap on sender and type names.
pub const MAX_NAME: usize = 100;
/// Length of a Pos_Quat payload.
pub const POS_QUAT_LEN: usize = 64;

/// System message type: sender description.
pub const TYPE_SENDER_DESCRIPTION: i32 = -1;
/// System message type: type description.
pub const TYPE_TYPE_DESCRIPTION: i32 = -2;
/// System message type: UDP description (the port travels in the sender field).
pub const TYPE_UDP_DESCRIPTION: i32 = -3;

/// Type name of tracker position + orientation reports.
pub const POS_QUAT: &str = "vrpn_Tracker Pos_Quat";
/// Type name of the liveness ping a remote device sends.
pub const PING: &str = "vrpn_Base ping_message";
/// Type name of the answer to a ping.
pub const PONG: &str = "vrpn_Base pong_message";

/// The cookie with log mode 0: magic, two spaces, `'0'`, five NULs.
pub fn cookie() -> [u8; COOKIE_LEN] {
    let mut c = [0u8; COOKIE_LEN];
    c[..16].copy_from_slice(MAGIC);
    c[16] = b' ';
    c[17] = b' ';
    c[18] = b'0';
    c
}

/// Checks a peer's cookie (major version 07 only).
pub fn check_cookie(buf: &[u8]) -> Result<(), WireError> {
    if buf.len() < COOKIE_LEN {
        return Err(WireError::Incomplete {
            needed: COOKIE_LEN - buf.len(),
        });
    }
    if !buf.starts_with(MAGIC_MAJOR) {
        return Err(WireError::Invalid { what: "cookie" });
    }
    Ok(())
}

/// Rounds up to a multiple of 8.
pub const fn padded(len: usize) -> usize {
    (len + 7) & !7
}

/// A decoded message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Header plus unpadded payload.
    pub len: u32,
    pub sec: u32,
    pub usec: u32,
    pub sender: i32,
    pub type_id: i32,
}

/// One message borrowed from a buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Message<'a> {
    pub header: Header,
    /// The unpadded payload.
    pub payload: &'a [u8],
}

fn be_u32(b: &[u8], at: usize) -> Option<u32> {
    let s = b.get(at..at + 4)?;
    Some(u32::from_be_bytes([s[0], s[1], s[2], s[3]]))
}

fn be_f64(b: &[u8], at: usize) -> Option<f64> {
    let s: [u8; 8] = b.get(at..at + 8)?.try_into().ok()?;
    Some(f64::from_be_bytes(s))
}

/// Decodes the header at the start of `buf`.
pub fn decode_header(buf: &[u8]) -> Result<Header, WireError> {
    if buf.len() < HEADER_LEN {
        return Err(WireError::Incomplete {
            needed: HEADER_LEN - buf.len(),
        });
    }
    let f = |i: usize| be_u32(buf, i * 4).unwrap_or(0);
    let header = Header {
        len: f(0),
        sec: f(1),
        usec: f(2),
        sender: f(3) as i32,
        type_id: f(4) as i32,
    };
    let len = header.len as usize;
    if len < HEADER_LEN {
        return Err(WireError::Invalid {
            what: "message length shorter than its header",
        });
    }
    if len > MAX_MESSAGE {
        return Err(WireError::TooLong {
            what: "VRPN message",
            len,
            cap: MAX_MESSAGE,
        });
    }
    Ok(header)
}

/// Decodes one message at the start of `buf`; returns it and the bytes it occupies
/// (including padding). `Incomplete` when `buf` holds only part of it.
pub fn decode_message(buf: &[u8]) -> Result<(Message<'_>, usize), WireError> {
    let header = decode_header(buf)?;
    let len = header.len as usize;
    let total = padded(len);
    if buf.len() < total {
        return Err(WireError::Incomplete {
            needed: total - buf.len(),
        });
    }
    let payload = buf.get(HEADER_LEN..len).ok_or(WireError::Invalid {
        what: "message length",
    })?;
    Ok((Message { header, payload }, total))
}

/// Appends one message (header, payload, zero padding) to `out`.
pub fn encode_message(
    out: &mut Vec<u8>,
    sec: u32,
    usec: u32,
    sender: i32,
    type_id: i32,
    payload: &[u8],
) {
    let len = HEADER_LEN + payload.len();
    out.extend_from_slice(&(len as u32).to_be_bytes());
    out.extend_from_slice(&sec.to_be_bytes());
    out.extend_from_slice(&usec.to_be_bytes());
    out.extend_from_slice(&sender.to_be_bytes());
    out.extend_from_slice(&type_id.to_be_bytes());
    out.extend_from_slice(&0u32.to_be_bytes());
    out.extend_from_slice(payload);
    out.resize(out.len() + padded(len) - len, 0);
}

/// Appends a sender (`TYPE_SENDER_DESCRIPTION`) or type (`TYPE_TYPE_DESCRIPTION`)
/// description of `id` named `name`: BE int32 length including the NUL, then the name.
/// Names longer than [`MAX_NAME`] are refused.
pub fn encode_description(
    out: &mut Vec<u8>,
    sec: u32,
    usec: u32,
    kind: i32,
    id: i32,
    name: &str,
) -> Result<(), WireError> {
    if name.len() > MAX_NAME || name.as_bytes().contains(&0) {
        return Err(WireError::TooLong {
            what: "VRPN name",
            len: name.len(),
            cap: MAX_NAME,
        });
    }
    let mut payload = [0u8; 4 + MAX_NAME + 1];
    let n = name.len() + 1;
    payload[..4].copy_from_slice(&(n as u32).to_be_bytes());
    payload[4..4 + name.len()].copy_from_slice(name.as_bytes());
    encode_message(out, sec, usec, id, kind, &payload[..4 + n]);
    Ok(())
}

/// Decodes the name in a sender or type description payload (trailing NULs removed).
pub fn decode_name(payload: &[u8]) -> Result<&str, WireError> {
    let n = be_u32(payload, 0).ok_or(WireError::Incomplete { needed: 4 })? as usize;
    if n > MAX_NAME + 1 {
        return Err(WireError::TooLong {
            what: "VRPN name",
            len: n,
            cap: MAX_NAME,
        });
    }
    let raw = payload.get(4..4 + n).ok_or(WireError::Incomplete {
        needed: (4 + n).saturating_sub(payload.len()),
    })?;
    let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    let name = std::str::from_utf8(&raw[..end]).map_err(|_| WireError::Invalid {
        what: "VRPN name (not UTF-8)",
    })?;
    if name.is_empty() {
        return Err(WireError::Invalid {
            what: "empty VRPN name",
        });
    }
    Ok(name)
}

/// Decodes a UDP description: the peer's address string in the payload, its port in the
/// header's sender field.
pub fn decode_udp_description(msg: &Message<'_>) -> Result<std::net::SocketAddr, WireError> {
    let end = msg
        .payload
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(msg.payload.len());
    let ip: std::net::IpAddr = std::str::from_utf8(&msg.payload[..end])
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .ok_or(WireError::Invalid {
            what: "UDP description address",
        })?;
    let port = u16::try_from(msg.header.sender).map_err(|_| WireError::Invalid {
        what: "UDP description port",
    })?;
    Ok(std::net::SocketAddr::new(ip, port))
}

/// Appends a UDP description telling the peer to send lossy messages to `addr`.
pub fn encode_udp_description(out: &mut Vec<u8>, sec: u32, usec: u32, addr: std::net::SocketAddr) {
    let mut ip = addr.ip().to_string().into_bytes();
    ip.push(0);
    encode_message(
        out,
        sec,
        usec,
        i32::from(addr.port()),
        TYPE_UDP_DESCRIPTION,
        &ip,
    );
}

/// A tracker report: sensor, position (metres) and quaternion x, y, z, w.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosQuat {
    pub sensor: i32,
    pub pos: [f64; 3],
    pub quat: [f64; 4],
}

impl PosQuat {
    /// The 64-byte payload: sensor, sensor again (padding), 3 + 4 f64, big-endian.
    pub fn encode(&self) -> [u8; POS_QUAT_LEN] {
        let mut b = [0u8; POS_QUAT_LEN];
        b[0..4].copy_from_slice(&self.sensor.to_be_bytes());
        b[4..8].copy_from_slice(&self.sensor.to_be_bytes());
        for (i, v) in self.pos.iter().chain(self.quat.iter()).enumerate() {
            b[8 + i * 8..16 + i * 8].copy_from_slice(&v.to_be_bytes());
        }
        b
    }

    /// Decodes a payload of exactly 64 bytes.
    pub fn decode(payload: &[u8]) -> Result<PosQuat, WireError> {
        if payload.len() < POS_QUAT_LEN {
            return Err(WireError::Incomplete {
                needed: POS_QUAT_LEN - payload.len(),
            });
        }
        if payload.len() > POS_QUAT_LEN {
            return Err(WireError::Invalid {
                what: "Pos_Quat length",
            });
        }
        let sensor = be_u32(payload, 0).unwrap_or(0) as i32;
        let mut v = [0f64; 7];
        for (i, x) in v.iter_mut().enumerate() {
            *x = be_f64(payload, 8 + i * 8).unwrap_or(0.0);
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(WireError::Invalid {
                what: "Pos_Quat value (not finite)",
            });
        }
        Ok(PosQuat {
            sensor,
            pos: [v[0], v[1], v[2]],
            quat: [v[3], v[4], v[5], v[6]],
        })
    }
}

/// Parses the call-back request a client sends by UDP: `"<ip> <port>\0"`.
pub fn decode_callback(buf: &[u8]) -> Result<std::net::SocketAddr, WireError> {
    if buf.len() > 64 {
        return Err(WireError::TooLong {
            what: "call-back request",
            len: buf.len(),
            cap: 64,
        });
    }
    let end = buf.iter().position(|&b| b == 0).ok_or(WireError::Invalid {
        what: "call-back request (no NUL)",
    })?;
    let text = std::str::from_utf8(&buf[..end]).map_err(|_| WireError::Invalid {
        what: "call-back request (not UTF-8)",
    })?;
    let mut it = text.split_whitespace();
    let (Some(ip), Some(port), None) = (it.next(), it.next(), it.next()) else {
        return Err(WireError::Invalid {
            what: "call-back request (want '<ip> <port>')",
        });
    };
    let ip: std::net::IpAddr = ip.parse().map_err(|_| WireError::Invalid {
        what: "call-back address",
    })?;
    let port: u16 = port.parse().map_err(|_| WireError::Invalid {
        what: "call-back port",
    })?;
    if port == 0 {
        return Err(WireError::Invalid {
            what: "call-back port 0",
        });
    }
    Ok(std::net::SocketAddr::new(ip, port))
}

/// The call-back request for a listener at `addr`.
pub fn encode_callback(addr: std::net::SocketAddr) -> Vec<u8> {
    let mut v = format!("{} {}", addr.ip(), addr.port()).into_bytes();
    v.push(0);
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn cookie_golden() {
        let mut want = b"vrpn: ver. 07.35  0".to_vec();
        want.extend_from_slice(&[0; 5]);
        assert_eq!(cookie().as_slice(), want.as_slice());
        assert!(check_cookie(&cookie()).is_ok());
        assert!(check_cookie(b"vrpn: ver. 07.38  0\0\0\0\0\0").is_ok());
        assert_eq!(
            check_cookie(b"vrpn: ver. 04.00  0\0\0\0\0\0"),
            Err(WireError::Invalid { what: "cookie" })
        );
        for n in 0..COOKIE_LEN {
            assert!(matches!(
                check_cookie(&cookie()[..n]),
                Err(WireError::Incomplete { .. })
            ));
        }
    }

    #[test]
    fn header_golden() {
        let mut out = Vec::new();
        encode_message(&mut out, 0x01020304, 0x0A0B0C0D, 7, -2, &[0xEE; 3]);
        #[rustfmt::skip]
        let want: [u8; 32] = [
            0, 0, 0, 27, 1, 2, 3, 4, 0x0A, 0x0B, 0x0C, 0x0D,
            0, 0, 0, 7, 0xFF, 0xFF, 0xFF, 0xFE, 0, 0, 0, 0,
            0xEE, 0xEE, 0xEE, 0, 0, 0, 0, 0,
        ];
        assert_eq!(out, want);
        let (m, used) = decode_message(&out).unwrap();
        assert_eq!(used, 32);
        assert_eq!(m.header.len, 27);
        assert_eq!(m.header.sender, 7);
        assert_eq!(m.header.type_id, -2);
        assert_eq!(m.payload, &[0xEE; 3]);
    }

    #[test]
    fn sender_description_golden() {
        let mut out = Vec::new();
        encode_description(&mut out, 0, 0, TYPE_SENDER_DESCRIPTION, 3, "T0").unwrap();
        // len = 24 + 4 + 3 = 31, padded to 32; payload = 00 00 00 03 'T' '0' 00.
        #[rustfmt::skip]
        let want: [u8; 32] = [
            0, 0, 0, 31, 0, 0, 0, 0, 0, 0, 0, 0,
            0, 0, 0, 3, 0xFF, 0xFF, 0xFF, 0xFF, 0, 0, 0, 0,
            0, 0, 0, 3, b'T', b'0', 0, 0,
        ];
        assert_eq!(out, want);
        let (m, _) = decode_message(&out).unwrap();
        assert_eq!(decode_name(m.payload), Ok("T0"));
        let mut long = Vec::new();
        assert!(encode_description(&mut long, 0, 0, -1, 0, &"x".repeat(101)).is_err());
        // A declared length over the cap is refused without reading further.
        assert!(matches!(
            decode_name(&[0, 0, 1, 0, b'a']),
            Err(WireError::TooLong { .. })
        ));
    }

    #[test]
    fn type_description_round_trip() {
        let mut out = Vec::new();
        encode_description(&mut out, 5, 6, TYPE_TYPE_DESCRIPTION, 1, POS_QUAT).unwrap();
        let (m, used) = decode_message(&out).unwrap();
        assert_eq!(used, out.len());
        assert_eq!(used % 8, 0);
        assert_eq!(m.header.type_id, TYPE_TYPE_DESCRIPTION);
        assert_eq!(m.header.sender, 1);
        assert_eq!(decode_name(m.payload), Ok(POS_QUAT));
    }

    #[test]
    fn pos_quat_golden() {
        let r = PosQuat {
            sensor: 0,
            pos: [1.0, -2.0, 0.5],
            quat: [0.0, 0.0, 0.0, 1.0],
        };
        let b = r.encode();
        // 1.0 = 3FF0..., -2.0 = C000..., 0.5 = 3FE0..., big-endian.
        let mut want = [0u8; 64];
        want[8] = 0x3F;
        want[9] = 0xF0;
        want[16] = 0xC0;
        want[24] = 0x3F;
        want[25] = 0xE0;
        want[56] = 0x3F;
        want[57] = 0xF0;
        assert_eq!(b, want);
        assert_eq!(PosQuat::decode(&b), Ok(r));
        let s = PosQuat { sensor: 2, ..r }.encode();
        assert_eq!(&s[..8], &[0, 0, 0, 2, 0, 0, 0, 2]);
        assert!(PosQuat::decode(&[0u8; 72]).is_err());
    }

    #[test]
    fn udp_description_and_callback_round_trip() {
        let a: std::net::SocketAddr = "127.0.0.1:45678".parse().unwrap();
        let mut out = Vec::new();
        encode_udp_description(&mut out, 0, 0, a);
        let (m, _) = decode_message(&out).unwrap();
        assert_eq!(decode_udp_description(&m), Ok(a));
        assert_eq!(encode_callback(a), b"127.0.0.1 45678\0");
        assert_eq!(decode_callback(b"127.0.0.1 45678\0"), Ok(a));
        assert!(decode_callback(b"127.0.0.1 45678").is_err());
        assert!(decode_callback(b"127.0.0.1\0").is_err());
        assert!(decode_callback(b"1.2.3.4 99999\0").is_err());
    }

    fn valid_stream() -> Vec<u8> {
        let mut out = Vec::new();
        encode_description(&mut out, 1, 2, TYPE_SENDER_DESCRIPTION, 0, "Tracker0").unwrap();
        let pq = PosQuat {
            sensor: 0,
            pos: [1.0, 2.0, 3.0],
            quat: [0.0, 0.0, 0.0, 1.0],
        };
        encode_message(&mut out, 1, 2, 0, 0, &pq.encode());
        out
    }

    #[test]
    fn every_prefix_is_incomplete() {
        let full = valid_stream();
        let (_, first) = decode_message(&full).unwrap();
        for n in 0..first {
            assert!(
                matches!(
                    decode_message(&full[..n]),
                    Err(WireError::Incomplete { .. })
                ),
                "prefix {n}"
            );
        }
        let second = &full[first..];
        for n in 0..second.len() {
            assert!(decode_message(&second[..n]).is_err());
        }
        let (m, _) = decode_message(second).unwrap();
        for n in 0..m.payload.len() {
            assert!(PosQuat::decode(&m.payload[..n]).is_err());
        }
    }

    #[test]
    fn oversized_message_is_refused() {
        let mut b = vec![0u8; 24];
        b[..4].copy_from_slice(&(70_000u32).to_be_bytes());
        assert!(matches!(decode_message(&b), Err(WireError::TooLong { .. })));
        b[..4].copy_from_slice(&(5u32).to_be_bytes());
        assert!(matches!(decode_message(&b), Err(WireError::Invalid { .. })));
    }

    #[test]
    fn fuzz_random_buffers_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let valid = valid_stream();
        let mut ok = 0;
        for i in 0..5000 {
            let mut b: Vec<u8> = if i % 2 == 0 {
                let n = rng.random_range(0..200);
                (0..n).map(|_| rng.random()).collect()
            } else {
                let mut v = valid.clone();
                let k = rng.random_range(0..v.len());
                v[k] = rng.random();
                v
            };
            if i % 3 == 0 {
                let cut = rng.random_range(0..=b.len());
                b.truncate(cut);
            }
            let mut rest = b.as_slice();
            while let Ok((m, used)) = decode_message(rest) {
                ok += 1;
                let _ = decode_name(m.payload);
                let _ = PosQuat::decode(m.payload);
                let _ = decode_udp_description(&m);
                rest = &rest[used..];
            }
            let _ = decode_callback(&b);
            let _ = check_cookie(&b);
        }
        assert!(ok > 0, "some mutated buffers still decode");
    }
}
