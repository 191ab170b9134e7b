//! Structure-aware mutation fuzzing of every decoder that reads bytes from outside: VRPN,
//! NatNet, MAVLink, CRTP, arena TOML and gateway TOML (see docs/fuzzing.md).
//!
//! Seeds are valid inputs built by the project's own encoders. Mutations are byte-level
//! (bit flips, interesting values, inserted, deleted and duplicated runs, splices,
//! truncation, extension) and format-aware: the framing is rebuilt after the body is
//! mutated (lengths, padding, CRCs), and count fields are set large or negative, so that
//! inputs get past the header checks into the body parsers. Each test fails on a panic
//! (naming the input in hex) and when too few inputs reached the body parser.
//!
//! `DACOOP_FUZZ_INPUTS=10000000 cargo test --release --test fuzz -- --test-threads=1
//! --nocapture` for a long run.

#[path = "fuzz/harness.rs"]
mod harness;

use std::path::Path;
use std::time::Instant;

use dacoop::arena::{Arena, ArenaError};
use dacoop::gateway::config::{ConfigError, GatewayConfig};
use dacoop::link::crtp::packet::{self, DecodeError as CrtpError, Incoming};
use dacoop::link::mavlink::codec::{self as mav, common::*, DecodeError as MavError};
use dacoop::link::mavlink::control::VehicleState;
use dacoop::mocap::natnet::codec as natnet;
use dacoop::mocap::vrpn::codec as vrpn;
use dacoop::mocap::WireError;
use harness::{hex, mutate_bytes, mutate_bytes_n, pick, run, set_count, Depth, FuzzRng};
use mavlink::{MavHeader, Message as _};
use rand::Rng;

// ---------------------------------------------------------------------------------------
// VRPN: a TCP/UDP stream of messages (header, payload, padding).

/// One message, before framing.
#[derive(Clone)]
struct VrpnMsg {
    sec: u32,
    usec: u32,
    sender: i32,
    type_id: i32,
    payload: Vec<u8>,
}

fn vrpn_seeds() -> Vec<Vec<VrpnMsg>> {
    let mut out = Vec::new();
    let mut bytes = Vec::new();
    let push = |bytes: &mut Vec<u8>, out: &mut Vec<Vec<VrpnMsg>>| {
        let mut msgs = Vec::new();
        let mut rest = bytes.as_slice();
        while let Ok((m, used)) = vrpn::decode_message(rest) {
            msgs.push(VrpnMsg {
                sec: m.header.sec,
                usec: m.header.usec,
                sender: m.header.sender,
                type_id: m.header.type_id,
                payload: m.payload.to_vec(),
            });
            rest = &rest[used..];
        }
        assert!(rest.is_empty() && !msgs.is_empty(), "seed decodes");
        out.push(msgs);
        bytes.clear();
    };
    // What a server sends a client: descriptions, then reports.
    for (i, name) in ["Tracker0", "cf1", "p1"].iter().enumerate() {
        vrpn::encode_description(
            &mut bytes,
            1,
            2,
            vrpn::TYPE_SENDER_DESCRIPTION,
            i as i32,
            name,
        )
        .expect("name fits");
    }
    vrpn::encode_description(
        &mut bytes,
        1,
        2,
        vrpn::TYPE_TYPE_DESCRIPTION,
        0,
        vrpn::POS_QUAT,
    )
    .expect("name fits");
    vrpn::encode_description(&mut bytes, 1, 2, vrpn::TYPE_TYPE_DESCRIPTION, 1, vrpn::PONG)
        .expect("name fits");
    for sensor in 0..3 {
        let pq = vrpn::PosQuat {
            sensor,
            pos: [1.0, -2.0, 0.5 + f64::from(sensor)],
            quat: [0.0, 0.0, 0.6, 0.8],
        };
        vrpn::encode_message(&mut bytes, 3, 4, sensor, 0, &pq.encode());
    }
    push(&mut bytes, &mut out);
    // What a client sends: its UDP description, a ping's descriptions, an empty ping.
    let udp: std::net::SocketAddr = "127.0.0.1:45678".parse().expect("addr");
    vrpn::encode_udp_description(&mut bytes, 0, 0, udp);
    let v6: std::net::SocketAddr = "[::1]:3883".parse().expect("addr");
    vrpn::encode_udp_description(&mut bytes, 0, 0, v6);
    vrpn::encode_description(&mut bytes, 0, 0, vrpn::TYPE_TYPE_DESCRIPTION, 2, vrpn::PING)
        .expect("name fits");
    vrpn::encode_message(&mut bytes, 0, 0, 0, 2, &[]);
    push(&mut bytes, &mut out);
    // One report alone (a UDP datagram).
    let pq = vrpn::PosQuat {
        sensor: 0,
        pos: [0.1, 0.2, 0.3],
        quat: [0.0, 0.0, 0.0, 1.0],
    };
    vrpn::encode_message(&mut bytes, 9, 9, 0, 0, &pq.encode());
    push(&mut bytes, &mut out);
    out
}

/// Interesting ids: the system types, small ids, the id cap's edges, extremes.
const VRPN_IDS: [i32; 12] = [-3, -2, -1, 0, 1, 2, 3, 255, 256, 1024, i32::MAX, i32::MIN];

fn vrpn_generate(rng: &mut FuzzRng, seeds: &[Vec<VrpnMsg>], flat: &[Vec<u8>]) -> Vec<u8> {
    let mut msgs: Vec<VrpnMsg> = Vec::new();
    for _ in 0..rng.random_range(1..=3) {
        let s = pick(rng, seeds);
        let from = rng.random_range(0..s.len());
        let to = rng.random_range(from + 1..=s.len());
        msgs.extend_from_slice(&s[from..to]);
    }
    // Structure-aware: mutate fields and payloads, then frame with the real encoder.
    for _ in 0..rng.random_range(1..=3) {
        let k = rng.random_range(0..msgs.len());
        let m = &mut msgs[k];
        match rng.random_range(0..9) {
            0 => m.sender = *pick(rng, &VRPN_IDS),
            1 => m.type_id = *pick(rng, &VRPN_IDS),
            // The name length prefix of a description.
            2 => {
                let n = m.payload.len().min(4);
                set_count(rng, &mut m.payload[..n], false);
            }
            3 => {
                let n = *pick(rng, &[0, 4, 5, 63, 64, 65, 101, 102, 105, 200]);
                let fill = rng.random();
                m.payload.resize(n, fill);
            }
            // A Pos_Quat value made NaN, infinite or huge.
            4 if m.payload.len() >= 16 => {
                let v = *pick(
                    rng,
                    &[f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e308, -0.0],
                );
                let at = 8 + 8 * rng.random_range(0..(m.payload.len() - 8) / 8);
                m.payload[at..at + 8].copy_from_slice(&v.to_be_bytes());
            }
            // A name without its NUL, or with odd bytes.
            5 if !m.payload.is_empty() => {
                let i = rng.random_range(0..m.payload.len());
                m.payload[i] = *pick(rng, &[0, b' ', 0xC3, 0xFF, b'0', b':']);
            }
            6 => {
                let other = pick(rng, flat).clone();
                mutate_bytes(rng, &mut m.payload, &other);
            }
            7 => msgs.push(msgs[rng.random_range(0..msgs.len())].clone()),
            _ => mutate_bytes_n(rng, &mut m.payload, &[], 3),
        }
    }
    let mut out = Vec::new();
    for m in &msgs {
        vrpn::encode_message(&mut out, m.sec, m.usec, m.sender, m.type_id, &m.payload);
    }
    // Sometimes break the framing too: the length word, or any byte.
    if rng.random_bool(0.3) {
        if rng.random_bool(0.4) {
            set_count(rng, &mut out[..4], false);
        } else {
            let other = pick(rng, flat);
            mutate_bytes_n(rng, &mut out, other, 3);
        }
    }
    out
}

/// Decodes a stream as the VRPN client and server do, checking what the codec promises.
fn vrpn_decode(b: &[u8]) -> Depth {
    let _ = vrpn::check_cookie(b);
    let mut rest = b;
    let (mut framed, mut refused) = (0, false);
    while !rest.is_empty() {
        let (m, used) = match vrpn::decode_message(rest) {
            Ok(x) => x,
            Err(WireError::Incomplete { needed }) => {
                assert!(needed > 0, "incomplete needs bytes");
                refused = true;
                break;
            }
            Err(_) => {
                refused = true;
                break;
            }
        };
        assert!(used <= rest.len() && used % 8 == 0 && used >= vrpn::HEADER_LEN);
        assert_eq!(m.payload.len() + vrpn::HEADER_LEN, m.header.len as usize);
        framed += 1;
        let ok = match m.header.type_id {
            vrpn::TYPE_SENDER_DESCRIPTION | vrpn::TYPE_TYPE_DESCRIPTION => {
                match vrpn::decode_name(m.payload) {
                    Ok(name) => {
                        assert!(!name.is_empty() && name.len() <= vrpn::MAX_NAME);
                        assert!(!name.contains('\0'));
                        true
                    }
                    Err(_) => false,
                }
            }
            vrpn::TYPE_UDP_DESCRIPTION => vrpn::decode_udp_description(&m).is_ok(),
            t if t < 0 => true,
            _ => match vrpn::PosQuat::decode(m.payload) {
                Ok(pq) => {
                    assert!(pq.pos.iter().chain(&pq.quat).all(|v| v.is_finite()));
                    true
                }
                // An empty message (a ping) is not a report, and is not refused.
                Err(_) => m.payload.is_empty(),
            },
        };
        refused |= !ok;
        rest = &rest[used..];
    }
    match (framed, refused) {
        (0, _) => Depth::Framing,
        (_, true) => Depth::Body,
        (_, false) => Depth::Accepted,
    }
}

#[test]
fn fuzz_vrpn_stream() {
    let seeds = vrpn_seeds();
    let flat: Vec<Vec<u8>> = seeds
        .iter()
        .map(|s| {
            let mut out = Vec::new();
            for m in s {
                vrpn::encode_message(&mut out, m.sec, m.usec, m.sender, m.type_id, &m.payload);
            }
            out
        })
        .collect();
    for f in &flat {
        assert_eq!(vrpn_decode(f), Depth::Accepted, "seed {}", hex(f));
    }
    let r = run(
        "vrpn",
        harness::inputs(),
        harness::seed(),
        |rng| vrpn_generate(rng, &seeds, &flat),
        vrpn_decode,
    );
    r.check(0.25, 0.15);
}

#[test]
fn fuzz_vrpn_callback() {
    let seeds: Vec<Vec<u8>> = ["127.0.0.1:45678", "[::1]:3883", "10.0.0.2:1"]
        .iter()
        .map(|a| vrpn::encode_callback(a.parse().expect("addr")))
        .collect();
    let r = run(
        "vrpn-callback",
        harness::inputs(),
        harness::seed(),
        |rng| {
            let mut b = pick(rng, &seeds).clone();
            if rng.random_bool(0.5) {
                // Token-level: replace the address or the port with an odd one.
                let text = String::from_utf8_lossy(&b[..b.len() - 1]).into_owned();
                let (ip, port) = text.split_once(' ').unwrap_or((&text, ""));
                let odd = [
                    "",
                    "0",
                    "-1",
                    "65535",
                    "65536",
                    "99999999999999999999",
                    "::",
                    "1.2.3",
                    " ",
                    "\u{0}",
                    "é",
                    "0x10",
                    "+1",
                    "256.1.1.1",
                ];
                let t = if rng.random_bool(0.5) {
                    format!("{} {port}", pick(rng, &odd))
                } else {
                    format!("{ip} {}", pick(rng, &odd))
                };
                b = t.into_bytes();
                b.push(0);
            }
            if rng.random_bool(0.5) {
                let other = pick(rng, &seeds).clone();
                mutate_bytes_n(rng, &mut b, &other, 3);
            }
            b
        },
        |b| {
            // Framing: the NUL-terminated text within the size cap; body: the address.
            match vrpn::decode_callback(b) {
                Ok(a) => {
                    assert_ne!(a.port(), 0);
                    Depth::Accepted
                }
                Err(WireError::TooLong { .. }) => Depth::Framing,
                Err(WireError::Invalid { what }) if what.contains("NUL") => Depth::Framing,
                Err(_) => Depth::Body,
            }
        },
    );
    r.check(0.25, 0.15);
}

// ---------------------------------------------------------------------------------------
// NatNet: datagrams of id, length, payload. The version is the server's, from its server
// info; a fuzz input carries it in two leading bytes (major, minor).

struct NatNetSeed {
    version: natnet::Version,
    id: u16,
    payload: Vec<u8>,
}

fn natnet_seeds() -> Vec<NatNetSeed> {
    let mut out = Vec::new();
    let split = |bytes: &[u8]| {
        let (id, p) = natnet::split_packet(bytes).expect("seed splits");
        (id, p.to_vec())
    };
    let body = |id: i32, x: f32| natnet::FrameBody {
        id,
        pos: [x, 2.0, -0.5],
        rot: [0.0, 0.0, 0.0, 1.0],
        mean_error: 0.001,
        params: 1,
    };
    let descs = |n: i32| {
        (1..=n)
            .map(|i| natnet::RigidBodyDesc {
                name: format!("cf{i}"),
                id: i,
                parent: -1,
                offset: [0.0, 0.0, 0.1],
            })
            .collect::<Vec<_>>()
    };
    for version in [natnet::Version::V3_1, natnet::Version::V4_1] {
        for n in [0, 1, 3] {
            let bodies: Vec<_> = (0..n).map(|i| body(i + 1, i as f32)).collect();
            let info = natnet::FrameInfo {
                frame_number: 42,
                timestamp: 12.5,
                params: 2 * (n % 2) as i16,
            };
            let mut bytes = Vec::new();
            assert!(natnet::encode_frame(
                version, &info, &bodies, 99, &mut bytes
            ));
            let (id, payload) = split(&bytes);
            out.push(NatNetSeed {
                version,
                id,
                payload,
            });
            let mut bytes = Vec::new();
            assert!(natnet::encode_model_defs(version, &descs(n), &mut bytes));
            let (id, payload) = split(&bytes);
            out.push(NatNetSeed {
                version,
                id,
                payload,
            });
        }
        let info = natnet::ServerInfo {
            app_name: "Motive".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: [version.major, version.minor, 0, 0],
            clock_frequency: 1_000_000,
            data_port: 1511,
            multicast: true,
            group: [239, 255, 42, 99],
        };
        let mut bytes = Vec::new();
        info.encode(&mut bytes);
        let (id, payload) = split(&bytes);
        out.push(NatNetSeed {
            version,
            id,
            payload,
        });
    }
    // Lists our encoder never writes, so their parsers have seeds too (layouts from the
    // NatNet SDK's PacketClient.cpp). 3.1 frame: one marker set "a" with one marker, one
    // legacy marker, one body, one skeleton with one body, one labeled marker, one force
    // plate and one device, each with one channel of two frames.
    let mut p = vec![9, 0, 0, 0, 1, 0, 0, 0, b'a', 0, 1, 0, 0, 0];
    p.extend_from_slice(&[0; 12]);
    p.extend_from_slice(&[1, 0, 0, 0]);
    p.extend_from_slice(&[0; 12]);
    let mut b38 = Vec::new();
    assert!(natnet::encode_frame(
        natnet::Version::V3_1,
        &natnet::FrameInfo {
            frame_number: 0,
            timestamp: 0.0,
            params: 0
        },
        &[body(7, 1.0)],
        0,
        &mut b38
    ));
    let b38 = b38[4 + 16..4 + 16 + 38].to_vec(); // after id, len, frame number and 2 counts
    p.extend_from_slice(&[1, 0, 0, 0]);
    p.extend_from_slice(&b38);
    p.extend_from_slice(&[1, 0, 0, 0, 3, 0, 0, 0, 1, 0, 0, 0]); // a skeleton, id 3, 1 body
    p.extend_from_slice(&b38);
    p.extend_from_slice(&[1, 0, 0, 0]);
    p.extend_from_slice(&[0; 26]);
    for _ in 0..2 {
        // one plate/device: id, 1 channel of 2 frames
        p.extend_from_slice(&[1, 0, 0, 0, 5, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]);
        p.extend_from_slice(&[0; 8]);
    }
    p.extend_from_slice(&[0; 40 + 2]);
    out.push(NatNetSeed {
        version: natnet::Version::V3_1,
        id: natnet::NAT_FRAMEOFDATA,
        payload: p,
    });
    // 3.1 model definitions: a marker set, a skeleton with one body, a camera.
    let mut rb = b"cf9\0".to_vec();
    rb.extend_from_slice(&[9, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF]);
    rb.extend_from_slice(&[0; 12]);
    rb.extend_from_slice(&[1, 0, 0, 0]); // one marker
    rb.extend_from_slice(&[0; 16]);
    let mut p = vec![3, 0, 0, 0];
    p.extend_from_slice(&[0, 0, 0, 0]);
    p.extend_from_slice(b"ms\0");
    p.extend_from_slice(&[2, 0, 0, 0]);
    p.extend_from_slice(b"m1\0m2\0");
    p.extend_from_slice(&[2, 0, 0, 0]);
    p.extend_from_slice(b"sk\0");
    p.extend_from_slice(&[4, 0, 0, 0, 1, 0, 0, 0]);
    p.extend_from_slice(&rb);
    p.extend_from_slice(&[5, 0, 0, 0]);
    p.extend_from_slice(b"cam\0");
    p.extend_from_slice(&[0; 28]);
    out.push(NatNetSeed {
        version: natnet::Version::V3_1,
        id: natnet::NAT_MODELDEF,
        payload: p,
    });
    // 4.1 model definitions: a skeleton (sized) holding one body with one named marker.
    let mut rb = b"cf9\0".to_vec();
    rb.extend_from_slice(&[9, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF]);
    rb.extend_from_slice(&[0; 12]);
    rb.extend_from_slice(&[1, 0, 0, 0]);
    rb.extend_from_slice(&[0; 16]);
    rb.extend_from_slice(b"mk\0");
    let mut sk = b"sk\0".to_vec();
    sk.extend_from_slice(&[4, 0, 0, 0, 1, 0, 0, 0]);
    sk.extend_from_slice(&rb);
    let mut p = vec![2, 0, 0, 0, 2, 0, 0, 0];
    p.extend_from_slice(&(sk.len() as i32).to_le_bytes());
    p.extend_from_slice(&sk);
    p.extend_from_slice(&[1, 0, 0, 0]);
    p.extend_from_slice(&(rb.len() as i32).to_le_bytes());
    p.extend_from_slice(&rb);
    out.push(NatNetSeed {
        version: natnet::Version::V4_1,
        id: natnet::NAT_MODELDEF,
        payload: p,
    });
    out
}

fn natnet_generate(rng: &mut FuzzRng, seeds: &[NatNetSeed], flat: &[Vec<u8>]) -> Vec<u8> {
    let s = pick(rng, seeds);
    let version = if rng.random_bool(0.9) {
        s.version
    } else {
        let (major, minor) = *pick(rng, &[(2, 9), (3, 0), (4, 0), (4, 2), (255, 255)]);
        natnet::Version { major, minor }
    };
    let mut id = s.id;
    let mut p = s.payload.clone();
    for _ in 0..rng.random_range(1..=3) {
        match rng.random_range(0..8) {
            // Counts and sizes: large, negative, off by one.
            0..=2 => set_count(rng, &mut p, true),
            3 => {
                let other = &pick(rng, flat)[6..];
                mutate_bytes(rng, &mut p, other);
            }
            // A name without its NUL, or not UTF-8.
            4 if !p.is_empty() => {
                let i = rng.random_range(0..p.len());
                p[i] = *pick(rng, &[0, 0xFF, 0xC3, b'x']);
            }
            // A float made NaN or infinite.
            5 if p.len() >= 4 => {
                let v = *pick(rng, &[f32::NAN, f32::INFINITY, f32::MIN, -0.0]);
                let i = rng.random_range(0..=p.len() - 4);
                p[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
            6 if rng.random_bool(0.2) => id = rng.random_range(0..16),
            _ => mutate_bytes_n(rng, &mut p, &[], 2),
        }
    }
    let mut out = vec![version.major, version.minor];
    natnet::encode_packet(&mut out, id, &p);
    if rng.random_bool(0.2) {
        // Break the framing: the length field or any byte.
        let other = pick(rng, flat).clone();
        let (_, packet) = out.split_at_mut(2);
        if rng.random_bool(0.5) && packet.len() >= 4 {
            let n = p.len() as u16;
            let v: u16 = *pick(rng, &[0, 1, 0xFFFF, n.wrapping_add(1), n.wrapping_sub(1)]);
            packet[2..4].copy_from_slice(&v.to_le_bytes());
        } else {
            let mut rest = packet.to_vec();
            mutate_bytes_n(rng, &mut rest, &other, 3);
            out.truncate(2);
            out.extend_from_slice(&rest);
        }
    }
    out
}

fn natnet_decode(b: &[u8]) -> Depth {
    let Some((v, d)) = b.split_at_checked(2) else {
        return Depth::Framing;
    };
    let version = natnet::Version {
        major: v[0],
        minor: v[1],
    };
    let Ok((id, p)) = natnet::split_packet(d) else {
        return Depth::Framing;
    };
    assert_eq!(p.len() + 4, d.len(), "the length field matches exactly");
    let ok = match id {
        natnet::NAT_SERVERINFO => natnet::ServerInfo::decode(p).is_ok(),
        natnet::NAT_MODELDEF => match natnet::decode_model_defs(version, p) {
            Ok(descs) => {
                assert!(descs.iter().all(|d| d.name.len() <= natnet::MAX_NAME));
                true
            }
            Err(_) => false,
        },
        natnet::NAT_FRAMEOFDATA => {
            let mut bodies = Vec::new();
            match natnet::decode_frame(version, p, &mut bodies) {
                Ok(_) => {
                    assert!(bodies.len() * natnet::RIGID_BODY_LEN <= p.len());
                    true
                }
                Err(_) => false,
            }
        }
        // Ids the client does not parse further.
        _ => return Depth::Framing,
    };
    if ok {
        Depth::Accepted
    } else {
        Depth::Body
    }
}

#[test]
fn fuzz_natnet() {
    let seeds = natnet_seeds();
    let flat: Vec<Vec<u8>> = seeds
        .iter()
        .map(|s| {
            let mut out = vec![s.version.major, s.version.minor];
            natnet::encode_packet(&mut out, s.id, &s.payload);
            out
        })
        .collect();
    for f in &flat {
        assert_eq!(natnet_decode(f), Depth::Accepted, "seed {}", hex(f));
    }
    let r = run(
        "natnet",
        harness::inputs(),
        harness::seed(),
        |rng| natnet_generate(rng, &seeds, &flat),
        natnet_decode,
    );
    r.check(0.2, 0.15);
}

// ---------------------------------------------------------------------------------------
// MAVLink: UDP datagrams and serial streams of v1 and v2 frames.

/// One frame, before framing (length and CRC are computed when it is built).
#[derive(Clone)]
struct RawFrame {
    v2: bool,
    flags: u8,
    seq: u8,
    sys: u8,
    comp: u8,
    msgid: u32,
    payload: Vec<u8>,
    signature: [u8; 13],
}

impl RawFrame {
    /// Reads a frame our encoder (or the crate's v1 writer) produced.
    fn parse(b: &[u8]) -> RawFrame {
        if b[0] == 0xFD {
            let len = usize::from(b[1]);
            RawFrame {
                v2: true,
                flags: b[2],
                seq: b[4],
                sys: b[5],
                comp: b[6],
                msgid: u32::from(b[7]) | u32::from(b[8]) << 8 | u32::from(b[9]) << 16,
                payload: b[10..10 + len].to_vec(),
                signature: [0; 13],
            }
        } else {
            let len = usize::from(b[1]);
            RawFrame {
                v2: false,
                flags: 0,
                seq: b[2],
                sys: b[3],
                comp: b[4],
                msgid: u32::from(b[5]),
                payload: b[6..6 + len].to_vec(),
                signature: [0; 13],
            }
        }
    }

    /// The frame's bytes with a correct length and CRC (the CRC_EXTRA of `msgid`).
    fn build(&self, out: &mut Vec<u8>) {
        let start = out.len();
        let len = self.payload.len().min(255);
        if self.v2 {
            let id = self.msgid.to_le_bytes();
            out.extend_from_slice(&[
                0xFD, len as u8, self.flags, 0, self.seq, self.sys, self.comp, id[0], id[1], id[2],
            ]);
        } else {
            out.extend_from_slice(&[
                0xFE,
                len as u8,
                self.seq,
                self.sys,
                self.comp,
                self.msgid as u8,
            ]);
        }
        out.extend_from_slice(&self.payload[..len]);
        let crc = mavlink::calculate_crc(&out[start + 1..], MavMessage::extra_crc(self.msgid));
        out.extend_from_slice(&crc.to_le_bytes());
        if self.v2 && self.flags & 1 != 0 {
            out.extend_from_slice(&self.signature);
        }
    }
}

fn mav_seed_messages() -> Vec<MavMessage> {
    vec![
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 6 << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        }),
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_ACCEPTED,
        }),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 1000,
            x: 1.0,
            y: 2.0,
            z: -0.5,
            vx: 0.1,
            vy: 0.2,
            vz: -0.1,
        }),
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
            landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
        }),
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            voltage_battery: 11_800,
            current_battery: -1,
            battery_remaining: 80,
            ..Default::default()
        }),
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: 1234,
            vx: -0.25,
            vy: 0.5,
            vz: -0.1,
            yaw: 1.5,
            type_mask: PositionTargetTypemask::from_bits_retain(mav::TYPE_MASK_VELOCITY_YAW),
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        }),
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            param2: 21196.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }),
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_WARNING,
            text: {
                let mut t = [0u8; 50];
                t[..11].copy_from_slice(b"Preflight X");
                t.into()
            },
        }),
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 5,
            roll: 0.1,
            pitch: -0.1,
            yaw: 3.0,
            ..Default::default()
        }),
        MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
            usec: 1_000_000,
            x: 1.0,
            y: 2.0,
            z: -0.5,
            yaw: 0.3,
            ..Default::default()
        }),
        MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
            voltages: [4000; 10],
            battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
            mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
            ..Default::default()
        }),
    ]
}

fn mav_seeds() -> Vec<RawFrame> {
    let mut out = Vec::new();
    for (i, msg) in mav_seed_messages().into_iter().enumerate() {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: i as u8,
        };
        out.push(RawFrame::parse(&mav::encode(header, &msg)));
        let mut v1 = Vec::new();
        if msg.message_id() < 256 && mavlink::write_v1_msg(&mut v1, header, &msg).is_ok() {
            out.push(RawFrame::parse(&v1));
        }
    }
    out
}

fn mav_generate(rng: &mut FuzzRng, seeds: &[RawFrame], ids: &[u32], flat: &[Vec<u8>]) -> Vec<u8> {
    let mut frames: Vec<RawFrame> = (0..rng.random_range(1..=3))
        .map(|_| pick(rng, seeds).clone())
        .collect();
    for _ in 0..rng.random_range(1..=3) {
        let k = rng.random_range(0..frames.len());
        let f = &mut frames[k];
        match rng.random_range(0..10) {
            // Enum fields out of range, bitmasks with unknown bits, odd floats.
            0..=2 => mutate_bytes_n(rng, &mut f.payload, &[], 3),
            3 => set_count(rng, &mut f.payload, true),
            // MAVLink 2 trims trailing zeros; receivers pad. And longer than the message.
            4 => {
                let n = rng.random_range(0..=255);
                f.payload.resize(n, 0);
            }
            // Another message's id on this payload.
            5 => f.msgid = *pick(rng, ids),
            6 => f.msgid = rng.random_range(0..1 << 24),
            // Signed, or with flags we must refuse.
            7 => {
                f.flags = *pick(rng, &[1, 2, 3, 0x80]);
                rng.fill(&mut f.signature);
            }
            8 => {
                f.sys = rng.random();
                f.comp = rng.random();
            }
            _ => f.v2 = !f.v2,
        }
    }
    let mut out = Vec::new();
    for f in &frames {
        if rng.random_bool(0.1) {
            out.extend((0..rng.random_range(1..8)).map(|_| rng.random::<u8>()));
        }
        f.build(&mut out);
    }
    if rng.random_bool(0.25) {
        let other = pick(rng, flat);
        mutate_bytes_n(rng, &mut out, other, 2);
    }
    out
}

/// Decodes as the link does (datagram and stream paths), applies the frames to the
/// vehicle state, and checks both paths agree on the frames.
fn mav_decode(b: &[u8]) -> Depth {
    let d = mav::decode_datagram(b);
    let mut state = VehicleState::default();
    let now = Instant::now();
    for f in &d.frames {
        let sys = u8::try_from(f.header.system_id).unwrap_or(0);
        state.apply(sys, f.header.component_id, &f.msg, now);
    }
    let _ = state.mode();
    let _ = state.altitude(now);
    let _ = state.airborne(now);
    if !b.is_empty() && b.len() <= mav::MAX_DATAGRAM {
        // The serial path, fed in uneven chunks, finds the same frames.
        let mut dec = mav::Decoder::new();
        let mut ids = Vec::new();
        for chunk in b.chunks(1 + b.len() % 7) {
            dec.push(chunk);
            while let Some(r) = dec.next_frame() {
                if let Ok(f) = r {
                    ids.push((f.header.sequence, f.msg.message_id()));
                }
            }
        }
        let want: Vec<_> = d
            .frames
            .iter()
            .map(|f| (f.header.sequence, f.msg.message_id()))
            .collect();
        assert_eq!(ids, want, "stream and datagram decoders disagree");
    }
    let payload_refused = d
        .errors
        .iter()
        .any(|e| matches!(e, MavError::BadPayload { .. }));
    if payload_refused {
        Depth::Body
    } else if d.frames.is_empty() {
        Depth::Framing
    } else {
        Depth::Accepted
    }
}

#[test]
fn fuzz_mavlink() {
    let seeds = mav_seeds();
    let ids: Vec<u32> = (0..20_000)
        .filter(|&i| MavMessage::default_message_from_id(i).is_some())
        .collect();
    assert!(ids.len() > 100, "the common dialect has its messages");
    let flat: Vec<Vec<u8>> = seeds
        .iter()
        .map(|f| {
            let mut out = Vec::new();
            f.build(&mut out);
            out
        })
        .collect();
    for f in &flat {
        assert_eq!(mav_decode(f), Depth::Accepted, "seed {}", hex(f));
    }
    let r = run(
        "mavlink",
        harness::inputs(),
        harness::seed(),
        |rng| mav_generate(rng, &seeds, &ids, &flat),
        mav_decode,
    );
    r.check(0.05, 0.35);
}

// ---------------------------------------------------------------------------------------
// CRTP: one packet per datagram, a header byte and up to 30 data bytes.

fn crtp_seeds() -> Vec<Vec<u8>> {
    let mut v = vec![
        packet::velocity_world(1.0, 0.5, -0.25, 0.0),
        packet::hover(0.5, 0.0, 0.0, 1.0),
        packet::stop_setpoint(),
        packet::notify_setpoint_stop(100),
        packet::hl_takeoff(0, 1.0, 0.0, true, 2.0),
        packet::hl_land(0, 0.0, 0.0, true, 2.0),
        packet::hl_stop(0),
        packet::hl_go_to(0, false, true, [1.0, 0.5, 1.0], 0.0, 2.0),
        packet::ext_pos(1.0, -0.25, 0.5),
        packet::ext_pose([1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]),
        packet::emergency_stop(),
        packet::emergency_stop_watchdog(),
        packet::supervisor_emergency_stop(),
        packet::supervisor_emergency_stop_watchdog(),
        packet::link_echo(),
        vec![packet::NULL_PROBE],
    ];
    let items: Vec<_> = (1..=4)
        .map(|id| packet::PackedPosition {
            id,
            position: [1.0, -0.5, 0.25],
        })
        .collect();
    v.extend(packet::packed_ext_pos(&items));
    v
}

fn crtp_generate(rng: &mut FuzzRng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut b = pick(rng, seeds).clone();
    if rng.random_bool(0.25) {
        // Byte-level, lengths unconstrained (empty and over-long datagrams too).
        let other = pick(rng, seeds).clone();
        mutate_bytes_n(rng, &mut b, &other, 4);
        return b;
    }
    // Structure-aware: a header on a port the decoder parses, a known type byte, a data
    // length near the layouts' exact lengths, and always within the 31-byte limit.
    for _ in 0..rng.random_range(1..=3) {
        match rng.random_range(0..6) {
            0 => {
                let any = rng.random_range(0..16);
                let port = *pick(rng, &[6, 7, 8, 9, 15, any]);
                b[0] = packet::header(port, rng.random_range(0..4));
                if rng.random_bool(0.3) {
                    b[0] &= 0xF3; // crazyflie-link leaves the link bits 0
                }
            }
            1 if b.len() > 1 => {
                let any = rng.random();
                b[1] = *pick(rng, &[0, 1, 3, 4, 7, 8, 10, 12, any]);
            }
            2 => {
                let n: usize = *pick(
                    rng,
                    &[1, 2, 3, 5, 6, 12, 13, 14, 15, 16, 17, 18, 24, 25, 29, 30],
                );
                let n = (n + rng.random_range(0..=2)).saturating_sub(1).min(31);
                let fill = rng.random();
                b.resize(n.max(1), fill);
            }
            3 if b.len() >= 5 => {
                let v = *pick(rng, &[f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 3.4e38]);
                let i = rng.random_range(1..=b.len() - 4);
                b[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
            _ => {
                let mut d = b.split_off(1);
                mutate_bytes_n(rng, &mut d, &[], 2);
                d.truncate(packet::MAX_DATA);
                b.extend_from_slice(&d);
            }
        }
    }
    b
}

fn crtp_decode(b: &[u8]) -> Depth {
    let r = packet::decode(b);
    assert_eq!(
        packet::well_formed(b),
        !matches!(r, Err(CrtpError::Empty | CrtpError::TooLong { .. })),
        "well_formed and decode agree on the size limits"
    );
    match r {
        Err(CrtpError::Empty | CrtpError::TooLong { .. }) => Depth::Framing,
        Err(CrtpError::BadLength { got, want, .. }) => {
            assert_ne!(got, want);
            assert!(got <= packet::MAX_DATA);
            Depth::Body
        }
        Err(CrtpError::NoType { .. }) => Depth::Body,
        // Well formed, but nothing parses it.
        Ok(Incoming::Unhandled { .. }) => Depth::Framing,
        Ok(_) => Depth::Accepted,
    }
}

#[test]
fn fuzz_crtp() {
    let seeds = crtp_seeds();
    for s in &seeds {
        assert_eq!(crtp_decode(s), Depth::Accepted, "seed {}", hex(s));
    }
    let r = run(
        "crtp",
        harness::inputs(),
        harness::seed(),
        |rng| crtp_generate(rng, &seeds),
        crtp_decode,
    );
    r.check(0.15, 0.15);
}

// ---------------------------------------------------------------------------------------
// TOML files: token-level mutations of valid files, plus byte-level ones.

/// Values a mutated key may get.
const TOML_VALUES: &[&str] = &[
    "nan",
    "+nan",
    "inf",
    "-inf",
    "0",
    "-0.0",
    "1",
    "-1",
    "0.001",
    "0.0009",
    "1e-300",
    "5e-324",
    "3.6",
    "1e9",
    "1e18",
    "1e300",
    "-1e300",
    "1.7976931348623157e308",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "true",
    "\"\"",
    "\"x\"",
    "\"../../../../etc/passwd\"",
    "\"/dev/zero\"",
    "\"C:\\\\nul\"",
    "\"\\u0000\"",
    "\"é\"",
    "\"vrpn://\"",
    "\"natnet://\"",
    "\"udp://\"",
    "\"radio://0/80/2M/E7E7E7E701\"",
    "\"serial::0\"",
    "\"udpin:0.0.0.0:14540\"",
    "\"rect\"",
    "\"circle\"",
    "\"pursuer\"",
    "\"evader\"",
    "\"evader-tracked\"",
    "\"y-up\"",
    "\"3.1\"",
    "\"apf\"",
    "[]",
    "[1.0]",
    "[1.0, 2.0, 3.0]",
    "[nan, 1.0]",
    "[inf, -inf]",
    "[1e300, 1e300]",
    "[-1e300, 1e300]",
    "[-1e6, 1e6]",
    "[0.0, 0.0]",
    "[1e5, 1e5]",
    "{}",
    "{ min = [0.0, 0.0], max = [1e6, 1e6] }",
    "1979-05-27T07:32:00Z",
];

/// Table headers a mutation may insert.
const TOML_TABLES: &[&str] = &[
    "[boundary]",
    "[[obstacles]]",
    "[random_circles]",
    "[spawn]",
    "[mocap]",
    "[safety]",
    "[sim]",
    "[server]",
    "[[drone]]",
    "[spawn.pursuers]",
];

/// Numbers (the first 21 of [`TOML_VALUES`]).
const TOML_NUMBERS: &[&str] = TOML_VALUES.split_at(21).0;

/// A number near `x`, a wild one, or (rarely) any value.
fn odd_number(rng: &mut FuzzRng, x: f64) -> String {
    match rng.random_range(0..8) {
        0..=1 => format!(
            "{:?}",
            x * pick(rng, &[-1.0, 0.0, 0.5, 2.0, 10.0, 1e3, 1e6])
        ),
        2..=3 => format!("{:?}", x + pick(rng, &[-1.0, -0.001, 0.001, 1.0, 100.0])),
        4 => format!("{}", (x as i64).wrapping_add(rng.random_range(-2..=2))),
        7 => pick(rng, TOML_VALUES).to_string(),
        _ => pick(rng, TOML_NUMBERS).to_string(),
    }
}

fn toml_generate(rng: &mut FuzzRng, seeds: &[&str], keys: &[String]) -> Vec<u8> {
    let text = *pick(rng, seeds);
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for _ in 0..rng.random_range(1..=3) {
        let n = lines.len();
        if n == 0 {
            lines.push(pick(rng, TOML_TABLES).to_string());
            continue;
        }
        let i = rng.random_range(0..n);
        match rng.random_range(0..10) {
            // A value replaced (whole, or one number inside it).
            0..=3 => {
                if let Some((k, v)) = lines[i].split_once('=') {
                    let v = v.trim();
                    let nums: Vec<(usize, usize)> = number_spans(v);
                    let new = if rng.random_bool(0.02) {
                        // Deep nesting: the parser must refuse it, not overflow its stack.
                        let d = *pick(rng, &[64, 1000, 20_000]);
                        let (open, close) = *pick(rng, &[("[", "]"), ("{a=", "}")]);
                        format!("{}{}", open.repeat(d), close.repeat(d))
                    } else if !nums.is_empty() && rng.random_bool(0.85) {
                        let (a, b) = *pick(rng, &nums);
                        let x: f64 = v[a..b].parse().unwrap_or(1.0);
                        format!("{}{}{}", &v[..a], odd_number(rng, x), &v[b..])
                    } else {
                        pick(rng, TOML_VALUES).to_string()
                    };
                    lines[i] = format!("{k}= {new}");
                }
            }
            // A key renamed to another known key (or an unknown one).
            4 => {
                if let Some((_, v)) = lines[i].split_once('=') {
                    let k = if rng.random_bool(0.8) {
                        pick(rng, keys).clone()
                    } else {
                        "unknown_key".to_string()
                    };
                    lines[i] = format!("{k} ={v}");
                }
            }
            // A line duplicated, deleted, or moved.
            5 => {
                let l = lines[i].clone();
                lines.insert(rng.random_range(0..=n), l);
            }
            6 => {
                lines.remove(i);
            }
            // A whole table duplicated or removed.
            7 => {
                let starts: Vec<usize> = (0..n).filter(|&j| lines[j].starts_with('[')).collect();
                if let Some(&s) = starts.get(rng.random_range(0..starts.len().max(1))) {
                    let e = (s + 1..n).find(|&j| lines[j].starts_with('[')).unwrap_or(n);
                    if rng.random_bool(0.5) {
                        let t: Vec<String> = lines[s..e].to_vec();
                        let at = rng.random_range(0..=n);
                        let at = if at > s && at < e { e } else { at };
                        lines.splice(at..at, t);
                    } else {
                        lines.drain(s..e);
                    }
                }
            }
            // A table header or a known key with an odd value inserted.
            8 => {
                let l = if rng.random_bool(0.4) {
                    pick(rng, TOML_TABLES).to_string()
                } else {
                    format!("{} = {}", pick(rng, keys), pick(rng, TOML_VALUES))
                };
                lines.insert(rng.random_range(0..=n), l);
            }
            _ => {
                let j = rng.random_range(0..n);
                lines.swap(i, j);
            }
        }
    }
    let mut out = lines.join("\n").into_bytes();
    if rng.random_bool(0.15) {
        let other = pick(rng, seeds).as_bytes().to_vec();
        mutate_bytes_n(rng, &mut out, &other, 3);
    }
    out
}

/// Byte spans of the numbers in a TOML value.
fn number_spans(v: &str) -> Vec<(usize, usize)> {
    let b = v.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit)) {
            let s = i;
            i += 1;
            while i < b.len() && (b[i].is_ascii_alphanumeric() || b"._-+".contains(&b[i])) {
                i += 1;
            }
            out.push((s, i));
        } else {
            i += 1;
        }
    }
    out
}

/// The keys of the seed files (`key = value` lines and inline-table keys).
fn toml_keys(seeds: &[&str], extra: &[&str]) -> Vec<String> {
    let mut keys: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    for s in seeds {
        for l in s.lines() {
            if let Some((k, _)) = l.split_once('=') {
                let k = k.trim();
                if !k.is_empty() && !k.starts_with('#') && !keys.iter().any(|x| x == k) {
                    keys.push(k.to_string());
                }
            }
        }
    }
    keys
}

const ARENA_TRAINING: &str = include_str!("../configs/arenas/training.toml");
const ARENA_CIRCLE: &str = include_str!("../configs/arenas/circle.toml");
const ARENA_BOUNDARY: &str = include_str!("../configs/arenas/boundary-only.toml");
/// A small arena with a circle obstacle and the spawn defaults.
const ARENA_SMALL: &str = r#"
boundary_spacing = 0.1
obstacle_spacing = 0.05
[boundary]
min = [-1.0, -1.0]
max = [4.0, 6.0]
[[obstacles]]
kind = "circle"
center = [1.8, 2.5]
radius = 0.3
[[obstacles]]
kind = "rect"
min = [0.5, 3.0]
max = [1.0, 3.5]
"#;

fn arena_decode(b: &[u8]) -> Depth {
    let text = String::from_utf8_lossy(b);
    match Arena::from_toml(&text, Path::new("fuzz.toml"), "fuzz") {
        Ok(a) => {
            assert!(!a.samples().is_empty());
            assert!(a
                .samples()
                .iter()
                .all(|p| p.x.is_finite() && p.y.is_finite()));
            Depth::Accepted
        }
        Err(e) => {
            assert!(
                e.to_string().contains("fuzz.toml"),
                "error names the file: {e}"
            );
            match e {
                ArenaError::Parse { .. } => Depth::Framing,
                ArenaError::Invalid { .. } => Depth::Body,
                other => panic!("from_toml cannot fail this way: {other}"),
            }
        }
    }
}

#[test]
fn fuzz_arena_toml() {
    let seeds = [ARENA_TRAINING, ARENA_CIRCLE, ARENA_BOUNDARY, ARENA_SMALL];
    for s in seeds {
        assert_eq!(arena_decode(s.as_bytes()), Depth::Accepted, "seed {s}");
    }
    let keys = toml_keys(&seeds, &["center", "radius", "count", "clearance", "seed"]);
    let r = run(
        "arena-toml",
        harness::inputs(),
        harness::seed(),
        |rng| toml_generate(rng, &seeds, &keys),
        arena_decode,
    );
    r.check(0.03, 0.08);
}

const GATEWAY_DEFAULT: &str = include_str!("../configs/default.toml");
/// NatNet, a tracked evader, a Crazyflie radio, and every optional table.
const GATEWAY_FULL: &str = r#"
arena = "circle"
policy = "apf"
apf_lambda = 571.4
apf_eta = 1e7
rate_hz = 20.0
seed = 7

[mocap]
uri = "natnet://192.168.1.10"
up = "y-up"
offset = [0.1, -0.2, 0.0]
sim_rate_hz = 100.0
sim_noise_m = 0.001
sim_latency_ms = 5
sim_dropout = 0.05
sim_natnet_version = "3.1"

[safety]
stale_land_s = 0.5
setup_timeout_s = 20.0

[sim]
tau_s = 0.2
accel_limit_mps2 = 3.0

[server]
token = "secret"

[[drone]]
name = "p1"
role = "pursuer"
link = "radio://0/80/2M/E7E7E7E701"
start = [0.5, 0.5]

[[drone]]
name = "p2"
role = "pursuer"
link = "serial:/dev/ttyUSB0:57600"
body = "rb2"

[[drone]]
name = "target"
role = "evader-tracked"
"#;

/// Whether every duration the gateway makes from a validated config is representable
/// (`Duration::from_secs_f64` panics otherwise): the control period, the simulated mocap
/// period, the link-loss and setup timeouts.
fn gateway_durations_convert(c: &GatewayConfig) -> bool {
    [
        1.0 / c.rate_hz,
        1.0 / c.mocap.sim_rate_hz,
        c.safety.link_loss_s,
        c.safety.setup_timeout_s,
        c.safety.stale_land_s,
    ]
    .into_iter()
    .all(|s| std::time::Duration::try_from_secs_f64(s).is_ok_and(|d| d.as_secs() < 1 << 40))
}

fn gateway_decode(b: &[u8]) -> Depth {
    let text = String::from_utf8_lossy(b);
    match GatewayConfig::parse(&text, Path::new("fuzz.toml")) {
        Ok(c) => {
            assert!(c.rate_hz.is_finite() && c.rate_hz > 0.0);
            let _ = c.axes();
            // Validation bounds every rate and duration: an accepted config builds them all
            // (`regression_gateway_config_rate_hz_1e_300_period_panics`).
            assert!(gateway_durations_convert(&c), "accepted: {text}");
            let _ = c.period();
            Depth::Accepted
        }
        Err(e) => {
            assert!(
                e.to_string().contains("fuzz.toml"),
                "error names the file: {e}"
            );
            match e {
                ConfigError::Parse { .. } => Depth::Framing,
                _ => Depth::Body,
            }
        }
    }
}

#[test]
fn fuzz_gateway_toml() {
    let seeds = [GATEWAY_DEFAULT, GATEWAY_FULL];
    for s in seeds {
        assert_eq!(gateway_decode(s.as_bytes()), Depth::Accepted, "seed {s}");
    }
    let keys = toml_keys(&seeds, &[]);
    let r = run(
        "gateway-toml",
        harness::inputs(),
        harness::seed(),
        |rng| toml_generate(rng, &seeds, &keys),
        gateway_decode,
    );
    r.check(0.02, 0.08);
}

// ---------------------------------------------------------------------------------------
// Regressions: inputs the fuzzer found, each named after its bug.

/// Found by `fuzz_arena_toml` (seed 1, input #329): a 3600 km boundary made the sample
/// grid allocate 7.3 GB and the process abort. Now refused, naming the key.
#[test]
fn regression_arena_huge_boundary_aborted_on_allocation() {
    let text = ARENA_BOUNDARY.replace("max = [3.6, 5.0]", "max = [3600000.0, 5.0]");
    assert_ne!(text, ARENA_BOUNDARY);
    let e = Arena::from_toml(&text, Path::new("big.toml"), "big").expect_err("refused");
    let msg = e.to_string();
    assert!(
        matches!(e, ArenaError::Invalid { ref key, .. } if key == "boundary"),
        "{msg}"
    );
    assert!(msg.contains("big.toml"), "{msg}");
    // Within the coordinate bound but wider than an arena may be: refused by its size.
    let text = ARENA_BOUNDARY.replace("max = [3.6, 5.0]", "max = [900.0, 5.0]");
    let e = Arena::from_toml(&text, Path::new("big.toml"), "big").expect_err("refused");
    let msg = e.to_string();
    assert!(
        msg.contains("boundary") && msg.contains("at most 100 m"),
        "{msg}"
    );
}

/// The other limits added with that fix: values that would overflow once converted to
/// millimetres, or ask for more circles than can be allocated, are refused by key.
#[test]
fn arena_limits_refuse_overflowing_values_by_key() {
    for (from, to, key) in [
        ("count = 5", "count = 9223372036854775807", "random_circles"),
        (
            "region_min = [0.5, 1.4]",
            "region_min = [-1e300, 1.4]",
            "random_circles",
        ),
        (
            "obstacle_spacing = 0.011",
            "obstacle_spacing = 1e300",
            "obstacle_spacing",
        ),
        ("radius = 0.25", "radius = 1e300", "random_circles"),
    ] {
        let text = ARENA_CIRCLE.replace(from, to);
        assert_ne!(text, ARENA_CIRCLE, "{from}");
        match Arena::from_toml(&text, Path::new("c.toml"), "c") {
            Err(ArenaError::Invalid { key: k, .. }) => assert_eq!(k, key, "{to}"),
            other => panic!("{to}: {other:?}"),
        }
    }
    // 2 001 obstacles of 0.5 m × 0.5 m sampled every millimetre: too many samples.
    let mut text = ARENA_SMALL.replace("obstacle_spacing = 0.05", "obstacle_spacing = 0.001");
    for _ in 0..2000 {
        text.push_str("[[obstacles]]\nkind = \"rect\"\nmin = [0.5, 3.0]\nmax = [1.0, 3.5]\n");
    }
    match Arena::from_toml(&text, Path::new("c.toml"), "c") {
        Err(e @ ArenaError::Invalid { .. }) => assert!(e.to_string().contains("samples"), "{e}"),
        other => panic!("{other:?}"),
    }
}

/// Found by `fuzz_gateway_toml` (seed 1, input #16694): `rate_hz = 1e-300` passes
/// validation (positive, at most 100) and `GatewayConfig::period` then panics converting
/// 1e300 s to a `Duration`; `link_loss_s`, `setup_timeout_s` and `mocap.sim_rate_hz`
/// had the same hole. Validation now bounds each (rates 1–100 Hz, 1–1000 Hz simulated;
/// durations 1 ms to a day).
#[test]
fn regression_gateway_config_rate_hz_1e_300_period_panics() {
    for (key, value) in [
        ("rate_hz = 20.0", "rate_hz = 1e-300"),
        ("setup_timeout_s = 20.0", "setup_timeout_s = 1e300"),
        ("sim_rate_hz = 100.0", "sim_rate_hz = 1e-300"),
    ] {
        let text = GATEWAY_FULL.replace(key, value);
        assert_ne!(text, GATEWAY_FULL);
        match GatewayConfig::parse(&text, Path::new("fuzz.toml")) {
            Ok(_) => panic!("{value} accepted"),
            Err(e) => assert!(e.to_string().contains("fuzz.toml"), "{e}"),
        }
    }
}
