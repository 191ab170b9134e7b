//! The NatNet wire format on byte slices: packet header, server info, model definitions
//! (rigid-body descriptions) and frames of data, for NatNet 3.x and 4.1. No sockets here.
//!
//! Little-endian and packed. 4.1 adds an i32 byte size after every count in a frame and
//! after every data-description type, an assets list and a precision timestamp.

use crate::mocap::WireError;

pub const NAT_CONNECT: u16 = 0;
pub const NAT_SERVERINFO: u16 = 1;
pub const NAT_REQUEST: u16 = 2;
pub const NAT_RESPONSE: u16 = 3;
pub const NAT_REQUEST_MODELDEF: u16 = 4;
pub const NAT_MODELDEF: u16 = 5;
pub const NAT_REQUEST_FRAMEOFDATA: u16 = 6;
pub const NAT_FRAMEOFDATA: u16 = 7;
pub const NAT_MESSAGESTRING: u16 = 8;
pub const NAT_DISCONNECT: u16 = 9;
pub const NAT_KEEPALIVE: u16 = 10;
pub const NAT_ECHOREQUEST: u16 = 12;
pub const NAT_ECHORESPONSE: u16 = 13;
/// The server's answer to a request it does not know.
pub const NAT_UNRECOGNIZED: u16 = 100;

/// Hard cap on one packet (the u16 length field allows a little less).
pub const MAX_PACKET: usize = 64 * 1024;
/// Hard cap on list counts in a frame or description packet.
const MAX_COUNT: usize = 10_000;
/// Hard cap on names.
pub const MAX_NAME: usize = 256;
/// Size of a 3.0+ rigid body in a frame.
pub const RIGID_BODY_LEN: usize = 38;
/// Size of the 3.0+ server info payload.
pub const SERVER_INFO_LEN: usize = 279;

/// A NatNet protocol version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Version {
    pub major: u8,
    pub minor: u8,
}

impl Version {
    pub const V3_1: Version = Version { major: 3, minor: 1 };
    pub const V4_1: Version = Version { major: 4, minor: 1 };
    /// Whether counts carry byte sizes (4.1 and later).
    pub fn sized(self) -> bool {
        self >= Version::V4_1
    }
}

/// A bounds-checked little-endian reader.
struct Rd<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Rd<'a> {
    fn new(b: &'a [u8]) -> Self {
        Rd { b, at: 0 }
    }
    fn rest(&self) -> usize {
        self.b.len().saturating_sub(self.at)
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self
            .at
            .checked_add(n)
            .ok_or(WireError::Invalid { what: "length" })?;
        let s = self.b.get(self.at..end).ok_or(WireError::Incomplete {
            needed: end - self.b.len().min(end),
        })?;
        self.at = end;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u16(&mut self) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.arr()?))
    }
    fn i16(&mut self) -> Result<i16, WireError> {
        Ok(i16::from_le_bytes(self.arr()?))
    }
    fn i32(&mut self) -> Result<i32, WireError> {
        Ok(i32::from_le_bytes(self.arr()?))
    }
    fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.arr()?))
    }
    fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.arr()?))
    }
    fn f32(&mut self) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(self.arr()?))
    }
    fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.arr()?))
    }
    fn f32s<const N: usize>(&mut self) -> Result<[f32; N], WireError> {
        let mut a = [0f32; N];
        for x in a.iter_mut() {
            *x = self.f32()?;
        }
        Ok(a)
    }
    /// A count, refused when negative, over the cap, or when `min_each` bytes per item
    /// cannot fit in what is left.
    fn count(&mut self, min_each: usize) -> Result<usize, WireError> {
        let n = self.i32()?;
        let n = usize::try_from(n).map_err(|_| WireError::Invalid {
            what: "negative count",
        })?;
        if n > MAX_COUNT {
            return Err(WireError::TooLong {
                what: "NatNet list",
                len: n,
                cap: MAX_COUNT,
            });
        }
        if n * min_each > self.rest() {
            return Err(WireError::Incomplete {
                needed: n * min_each - self.rest(),
            });
        }
        Ok(n)
    }
    /// A NUL-terminated string of at most [`MAX_NAME`] bytes.
    fn cstr(&mut self) -> Result<&'a str, WireError> {
        let rest = self.b.get(self.at..).unwrap_or(&[]);
        let window = &rest[..rest.len().min(MAX_NAME + 1)];
        let Some(end) = window.iter().position(|&c| c == 0) else {
            return if rest.len() > MAX_NAME {
                Err(WireError::TooLong {
                    what: "NatNet name",
                    len: rest.len(),
                    cap: MAX_NAME,
                })
            } else {
                Err(WireError::Incomplete { needed: 1 })
            };
        };
        let s = std::str::from_utf8(&window[..end]).map_err(|_| WireError::Invalid {
            what: "NatNet name (not UTF-8)",
        })?;
        self.at += end + 1;
        Ok(s)
    }
}

/// Splits a datagram into message id and payload; the length field must match exactly.
pub fn split_packet(d: &[u8]) -> Result<(u16, &[u8]), WireError> {
    if d.len() > MAX_PACKET {
        return Err(WireError::TooLong {
            what: "NatNet packet",
            len: d.len(),
            cap: MAX_PACKET,
        });
    }
    let mut r = Rd::new(d);
    let id = r.u16()?;
    let len = r.u16()? as usize;
    let payload = r.take(len)?;
    if r.rest() != 0 {
        return Err(WireError::Invalid {
            what: "NatNet packet length",
        });
    }
    Ok((id, payload))
}

/// Writes the 4-byte header with a placeholder length; [`finish_packet`] patches it.
pub fn start_packet(out: &mut Vec<u8>, id: u16) -> usize {
    let at = out.len();
    out.extend_from_slice(&id.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    at
}

/// Patches the length of the packet started at `at`; false when it is too long.
pub fn finish_packet(out: &mut [u8], at: usize) -> bool {
    let len = out.len() - at - 4;
    match u16::try_from(len) {
        Ok(l) => {
            out[at + 2..at + 4].copy_from_slice(&l.to_le_bytes());
            true
        }
        Err(_) => false,
    }
}

/// A whole packet with this id and payload.
pub fn encode_packet(out: &mut Vec<u8>, id: u16, payload: &[u8]) {
    let at = start_packet(out, id);
    out.extend_from_slice(payload);
    let _ = finish_packet(out, at);
}

/// Server info: the reply to connect.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerInfo {
    pub app_name: String,
    pub app_version: [u8; 4],
    pub natnet_version: [u8; 4],
    pub clock_frequency: u64,
    pub data_port: u16,
    pub multicast: bool,
    pub group: [u8; 4],
}

impl ServerInfo {
    /// The NatNet version it announces.
    pub fn version(&self) -> Version {
        Version {
            major: self.natnet_version[0],
            minor: self.natnet_version[1],
        }
    }
    /// Appends the whole packet (id 1, 279-byte payload).
    pub fn encode(&self, out: &mut Vec<u8>) {
        let at = start_packet(out, NAT_SERVERINFO);
        let mut name = [0u8; 256];
        let n = self.app_name.len().min(255);
        name[..n].copy_from_slice(&self.app_name.as_bytes()[..n]);
        out.extend_from_slice(&name);
        out.extend_from_slice(&self.app_version);
        out.extend_from_slice(&self.natnet_version);
        out.extend_from_slice(&self.clock_frequency.to_le_bytes());
        out.extend_from_slice(&self.data_port.to_le_bytes());
        out.push(u8::from(self.multicast));
        out.extend_from_slice(&self.group);
        let _ = finish_packet(out, at);
    }
    /// Decodes a payload; the 3.0+ tail is optional.
    pub fn decode(p: &[u8]) -> Result<ServerInfo, WireError> {
        let mut r = Rd::new(p);
        let name = r.take(256)?;
        let end = name.iter().position(|&c| c == 0).unwrap_or(name.len());
        let app_name = String::from_utf8_lossy(&name[..end]).into_owned();
        let app_version = r.arr()?;
        let natnet_version: [u8; 4] = r.arr()?;
        let mut info = ServerInfo {
            app_name,
            app_version,
            natnet_version,
            clock_frequency: 0,
            data_port: 0,
            multicast: false,
            group: [0; 4],
        };
        if natnet_version[0] >= 3 && r.rest() >= 15 {
            info.clock_frequency = r.u64()?;
            info.data_port = r.u16()?;
            info.multicast = r.arr::<1>()?[0] != 0;
            info.group = r.arr()?;
        }
        Ok(info)
    }
}

/// A rigid-body description from the model definitions.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBodyDesc {
    pub name: String,
    pub id: i32,
    pub parent: i32,
    pub offset: [f32; 3],
}

const DESC_MARKERSET: i32 = 0;
const DESC_RIGIDBODY: i32 = 1;
const DESC_SKELETON: i32 = 2;
const DESC_CAMERA: i32 = 5;

/// Appends the model-definition packet (id 5) describing these rigid bodies (no markers).
pub fn encode_model_defs(v: Version, bodies: &[RigidBodyDesc], out: &mut Vec<u8>) -> bool {
    let at = start_packet(out, NAT_MODELDEF);
    out.extend_from_slice(&(bodies.len() as i32).to_le_bytes());
    for b in bodies {
        out.extend_from_slice(&DESC_RIGIDBODY.to_le_bytes());
        let size_at = out.len();
        if v.sized() {
            out.extend_from_slice(&[0; 4]);
        }
        let start = out.len();
        let name = b.name.as_bytes();
        out.extend_from_slice(&name[..name.len().min(MAX_NAME)]);
        out.push(0);
        out.extend_from_slice(&b.id.to_le_bytes());
        out.extend_from_slice(&b.parent.to_le_bytes());
        for x in b.offset {
            out.extend_from_slice(&x.to_le_bytes());
        }
        if v.major >= 3 {
            out.extend_from_slice(&0i32.to_le_bytes());
        }
        if v.sized() {
            let size = (out.len() - start) as i32;
            out[size_at..size_at + 4].copy_from_slice(&size.to_le_bytes());
        }
    }
    finish_packet(out, at)
}

fn decode_rb_desc(r: &mut Rd<'_>, v: Version) -> Result<RigidBodyDesc, WireError> {
    let name = r.cstr()?.to_string();
    let id = r.i32()?;
    let parent = r.i32()?;
    let offset = r.f32s::<3>()?;
    if v >= (Version { major: 4, minor: 2 }) {
        r.take(16)?;
    }
    if v.major >= 3 {
        let n = r.count(16)?;
        r.take(n * 16)?;
        if v.major >= 4 {
            for _ in 0..n {
                r.cstr()?;
            }
        }
    }
    Ok(RigidBodyDesc {
        name,
        id,
        parent,
        offset,
    })
}

/// Decodes a model-definition payload into its rigid-body descriptions (also those inside
/// skeletons). Before 4.1 a description type this decoder does not know ends the walk
/// (there is no size to skip it); what came before is kept.
pub fn decode_model_defs(v: Version, p: &[u8]) -> Result<Vec<RigidBodyDesc>, WireError> {
    let mut r = Rd::new(p);
    let n = r.count(4)?;
    let mut out = Vec::with_capacity(n.min(64));
    for _ in 0..n {
        let kind = r.i32()?;
        if v.sized() {
            let size = r.count(1)?;
            let body = r.take(size)?;
            if kind == DESC_RIGIDBODY {
                let mut br = Rd::new(body);
                out.push(decode_rb_desc(&mut br, v)?);
            } else if kind == DESC_SKELETON {
                let mut br = Rd::new(body);
                br.cstr()?;
                br.i32()?;
                for _ in 0..br.count(1)? {
                    out.push(decode_rb_desc(&mut br, v)?);
                }
            }
            continue;
        }
        match kind {
            DESC_MARKERSET => {
                r.cstr()?;
                for _ in 0..r.count(1)? {
                    r.cstr()?;
                }
            }
            DESC_RIGIDBODY => out.push(decode_rb_desc(&mut r, v)?),
            DESC_SKELETON => {
                r.cstr()?;
                r.i32()?;
                for _ in 0..r.count(1)? {
                    out.push(decode_rb_desc(&mut r, v)?);
                }
            }
            DESC_CAMERA => {
                r.cstr()?;
                r.take(28)?;
            }
            other => {
                tracing::debug!(other, "NatNet description type without a size; stopping");
                break;
            }
        }
    }
    Ok(out)
}

/// One rigid body in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameBody {
    pub id: i32,
    pub pos: [f32; 3],
    /// x, y, z, w.
    pub rot: [f32; 4],
    pub mean_error: f32,
    /// Bit 0: tracking valid.
    pub params: i16,
}

impl FrameBody {
    pub fn tracking_valid(&self) -> bool {
        self.params & 1 != 0
    }
}

/// The frame-level fields besides the bodies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    pub frame_number: i32,
    pub timestamp: f64,
    /// Bit 1: tracked models changed (re-read model definitions).
    pub params: i16,
}

/// Appends a frame-of-data packet (id 7) with these rigid bodies and nothing else.
/// False when it would not fit in one packet.
pub fn encode_frame(
    v: Version,
    info: &FrameInfo,
    bodies: &[FrameBody],
    stamp: u64,
    out: &mut Vec<u8>,
) -> bool {
    let at = start_packet(out, NAT_FRAMEOFDATA);
    let empty = |out: &mut Vec<u8>| {
        out.extend_from_slice(&0i32.to_le_bytes());
        if v.sized() {
            out.extend_from_slice(&0i32.to_le_bytes());
        }
    };
    out.extend_from_slice(&info.frame_number.to_le_bytes());
    empty(out); // marker sets
    empty(out); // legacy other markers
    out.extend_from_slice(&(bodies.len() as i32).to_le_bytes());
    if v.sized() {
        out.extend_from_slice(&((bodies.len() * RIGID_BODY_LEN) as i32).to_le_bytes());
    }
    for b in bodies {
        out.extend_from_slice(&b.id.to_le_bytes());
        for x in b.pos.iter().chain(b.rot.iter()) {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out.extend_from_slice(&b.mean_error.to_le_bytes());
        out.extend_from_slice(&b.params.to_le_bytes());
    }
    empty(out); // skeletons
    if v.sized() {
        empty(out); // assets
    }
    empty(out); // labeled markers
    empty(out); // force plates
    empty(out); // devices
    out.extend_from_slice(&0u32.to_le_bytes()); // timecode
    out.extend_from_slice(&0u32.to_le_bytes()); // timecode sub
    out.extend_from_slice(&info.timestamp.to_le_bytes());
    for _ in 0..3 {
        out.extend_from_slice(&stamp.to_le_bytes());
    }
    if v.sized() {
        let secs = info.timestamp.max(0.0);
        out.extend_from_slice(&(secs as u32).to_le_bytes());
        out.extend_from_slice(&((secs.fract() * 4_294_967_296.0) as u32).to_le_bytes());
    }
    out.extend_from_slice(&info.params.to_le_bytes());
    out.extend_from_slice(&0i32.to_le_bytes()); // end of data
    finish_packet(out, at)
}

fn skip_sized(r: &mut Rd<'_>) -> Result<(), WireError> {
    r.count(0)?;
    let size = r.count(1)?;
    r.take(size)?;
    Ok(())
}

fn decode_body(r: &mut Rd<'_>) -> Result<FrameBody, WireError> {
    Ok(FrameBody {
        id: r.i32()?,
        pos: r.f32s()?,
        rot: r.f32s()?,
        mean_error: r.f32()?,
        params: r.i16()?,
    })
}

/// Decodes a frame-of-data payload (3.0 and later), appending its rigid bodies to
/// `bodies` (cleared first; reuse the vector to avoid allocating per frame).
pub fn decode_frame(
    v: Version,
    p: &[u8],
    bodies: &mut Vec<FrameBody>,
) -> Result<FrameInfo, WireError> {
    bodies.clear();
    if v.major < 3 {
        return Err(WireError::Invalid {
            what: "NatNet version before 3.0",
        });
    }
    let mut r = Rd::new(p);
    let frame_number = r.i32()?;
    if v.sized() {
        skip_sized(&mut r)?; // marker sets
        skip_sized(&mut r)?; // legacy markers
        let n = r.count(RIGID_BODY_LEN)?;
        let size = r.count(1)?;
        if size != n * RIGID_BODY_LEN {
            return Err(WireError::Invalid {
                what: "rigid body list size",
            });
        }
        for _ in 0..n {
            bodies.push(decode_body(&mut r)?);
        }
        for _ in 0..5 {
            skip_sized(&mut r)?; // skeletons, assets, labeled markers, plates, devices
        }
    } else {
        for _ in 0..r.count(5)? {
            r.cstr()?;
            let m = r.count(12)?;
            r.take(m * 12)?;
        }
        let m = r.count(12)?;
        r.take(m * 12)?;
        for _ in 0..r.count(RIGID_BODY_LEN)? {
            bodies.push(decode_body(&mut r)?);
        }
        for _ in 0..r.count(8)? {
            r.i32()?;
            let m = r.count(RIGID_BODY_LEN)?;
            r.take(m * RIGID_BODY_LEN)?;
        }
        let m = r.count(26)?;
        r.take(m * 26)?;
        for _ in 0..2 {
            // force plates, devices: id, channels of (frames, f32 × frames)
            for _ in 0..r.count(8)? {
                r.i32()?;
                for _ in 0..r.count(4)? {
                    let f = r.count(4)?;
                    r.take(f * 4)?;
                }
            }
        }
    }
    r.u32()?;
    r.u32()?;
    let timestamp = r.f64()?;
    r.u64()?;
    r.u64()?;
    r.u64()?;
    if v.sized() {
        r.u32()?;
        r.u32()?;
    }
    let params = r.i16()?;
    // The end-of-data tag is optional (not every sender writes it).
    match r.rest() {
        0 => {}
        4 => {
            r.i32()?;
        }
        _ => {
            return Err(WireError::Invalid {
                what: "bytes after the frame",
            })
        }
    }
    Ok(FrameInfo {
        frame_number,
        timestamp,
        params,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn body() -> FrameBody {
        FrameBody {
            id: 1,
            pos: [1.0, 2.0, -0.5],
            rot: [0.0, 0.0, 0.0, 1.0],
            mean_error: 0.0,
            params: 1,
        }
    }

    fn frame(v: Version) -> Vec<u8> {
        let mut out = Vec::new();
        let info = FrameInfo {
            frame_number: 5,
            timestamp: 0.0,
            params: 0,
        };
        assert!(encode_frame(v, &info, &[body()], 0, &mut out));
        out
    }

    /// 1.0f32 = 0000803F, 2.0 = 00000040, -0.5 = 0000BF00 reversed → 000000BF.
    const BODY_LE: [u8; 38] = [
        1, 0, 0, 0, 0, 0, 0x80, 0x3F, 0, 0, 0, 0x40, 0, 0, 0, 0xBF, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
        0, 0, 0, 0, 0x80, 0x3F, 0, 0, 0, 0, 1, 0,
    ];

    #[test]
    fn frame_3_1_golden() {
        let f = frame(Version::V3_1);
        let mut want = vec![7, 0, 0, 0, 5, 0, 0, 0];
        want.extend_from_slice(&[0; 4]); // marker sets
        want.extend_from_slice(&[0; 4]); // legacy markers
        want.extend_from_slice(&[1, 0, 0, 0]);
        want.extend_from_slice(&BODY_LE);
        want.extend_from_slice(&[0; 16]); // skeletons, labeled, plates, devices
        want.extend_from_slice(&[0; 8 + 8 + 24]); // timecode, timestamp, stamps
        want.extend_from_slice(&[0; 2 + 4]); // params, end of data
        let len = (want.len() - 4) as u16;
        want[2..4].copy_from_slice(&len.to_le_bytes());
        assert_eq!(len, 4 + 8 + 4 + 38 + 16 + 40 + 6);
        assert_eq!(f, want);
        let (id, p) = split_packet(&f).unwrap();
        assert_eq!(id, NAT_FRAMEOFDATA);
        let mut bodies = Vec::new();
        let info = decode_frame(Version::V3_1, p, &mut bodies).unwrap();
        assert_eq!(info.frame_number, 5);
        assert_eq!(bodies, vec![body()]);
    }

    #[test]
    fn frame_4_1_golden() {
        let f = frame(Version::V4_1);
        let mut want = vec![7, 0, 0, 0, 5, 0, 0, 0];
        want.extend_from_slice(&[0; 8]); // marker sets: count, size
        want.extend_from_slice(&[0; 8]); // legacy markers
        want.extend_from_slice(&[1, 0, 0, 0, 38, 0, 0, 0]);
        want.extend_from_slice(&BODY_LE);
        want.extend_from_slice(&[0; 8 * 5]); // skeletons, assets, labeled, plates, devices
        want.extend_from_slice(&[0; 8 + 8 + 24 + 8]); // + precision timestamp
        want.extend_from_slice(&[0; 2 + 4]);
        let len = (want.len() - 4) as u16;
        want[2..4].copy_from_slice(&len.to_le_bytes());
        assert_eq!(f, want);
        let (_, p) = split_packet(&f).unwrap();
        let mut bodies = Vec::new();
        decode_frame(Version::V4_1, p, &mut bodies).unwrap();
        assert_eq!(bodies, vec![body()]);
        // A 4.1 frame is not a valid 3.1 frame.
        assert!(decode_frame(Version::V3_1, p, &mut bodies).is_err());
    }

    #[test]
    fn frame_3_1_with_other_lists_decodes() {
        // Hand-built: one marker set "a" with one marker, one legacy marker, no bodies,
        // one labeled marker, no plates or devices; no end-of-data tag.
        let mut p = vec![9, 0, 0, 0, 1, 0, 0, 0, b'a', 0, 1, 0, 0, 0];
        p.extend_from_slice(&[0; 12]);
        p.extend_from_slice(&[1, 0, 0, 0]);
        p.extend_from_slice(&[0; 12]);
        p.extend_from_slice(&[0, 0, 0, 0]); // bodies
        p.extend_from_slice(&[0, 0, 0, 0]); // skeletons
        p.extend_from_slice(&[1, 0, 0, 0]);
        p.extend_from_slice(&[0; 26]);
        p.extend_from_slice(&[0; 8]); // plates, devices
        p.extend_from_slice(&[0; 40 + 2]);
        let mut bodies = vec![body()];
        let info = decode_frame(Version::V3_1, &p, &mut bodies).unwrap();
        assert_eq!(info.frame_number, 9);
        assert!(bodies.is_empty());
    }

    #[test]
    fn server_info_golden() {
        let info = ServerInfo {
            app_name: "Motive".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: [4, 1, 0, 0],
            clock_frequency: 1_000_000,
            data_port: 1511,
            multicast: true,
            group: [239, 255, 42, 99],
        };
        let mut out = Vec::new();
        info.encode(&mut out);
        assert_eq!(out.len(), 4 + 279);
        assert_eq!(&out[..4], &[1, 0, 0x17, 0x01]); // 279 = 0x0117
        assert_eq!(&out[4..10], b"Motive");
        assert!(out[10..260].iter().all(|&b| b == 0));
        assert_eq!(&out[260..268], &[3, 1, 0, 0, 4, 1, 0, 0]);
        assert_eq!(&out[268..276], &[0x40, 0x42, 0x0F, 0, 0, 0, 0, 0]);
        assert_eq!(&out[276..283], &[0xE7, 0x05, 1, 239, 255, 42, 99]);
        let (id, p) = split_packet(&out).unwrap();
        assert_eq!(id, NAT_SERVERINFO);
        assert_eq!(ServerInfo::decode(p), Ok(info));
        for n in 0..264 {
            assert!(ServerInfo::decode(&p[..n]).is_err());
        }
    }

    #[test]
    fn model_defs_golden() {
        let rb = RigidBodyDesc {
            name: "cf1".into(),
            id: 2,
            parent: -1,
            offset: [0.0, 0.0, 1.0],
        };
        let mut body = b"cf1\0".to_vec();
        body.extend_from_slice(&[2, 0, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF]);
        body.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x80, 0x3F]);
        body.extend_from_slice(&[0, 0, 0, 0]); // no markers
        for (v, sized) in [(Version::V3_1, false), (Version::V4_1, true)] {
            let mut out = Vec::new();
            assert!(encode_model_defs(v, std::slice::from_ref(&rb), &mut out));
            let mut want = vec![5, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0];
            if sized {
                want.extend_from_slice(&(body.len() as i32).to_le_bytes());
            }
            want.extend_from_slice(&body);
            let len = (want.len() - 4) as u16;
            want[2..4].copy_from_slice(&len.to_le_bytes());
            assert_eq!(out, want, "{v:?}");
            let (_, p) = split_packet(&out).unwrap();
            assert_eq!(decode_model_defs(v, p), Ok(vec![rb.clone()]));
            for n in 0..p.len() {
                assert!(decode_model_defs(v, &p[..n]).is_err(), "{v:?} prefix {n}");
            }
        }
    }

    #[test]
    fn every_prefix_of_a_frame_fails() {
        for v in [Version::V3_1, Version::V4_1] {
            let f = frame(v);
            for n in 0..f.len() {
                assert!(split_packet(&f[..n]).is_err(), "{v:?} packet prefix {n}");
            }
            let (_, p) = split_packet(&f).unwrap();
            let mut bodies = Vec::new();
            for n in 0..p.len() {
                // Only the optional end-of-data tag may be missing.
                let r = decode_frame(v, &p[..n], &mut bodies);
                assert_eq!(r.is_ok(), n == p.len() - 4, "{v:?} payload prefix {n}");
            }
        }
    }

    #[test]
    fn huge_counts_are_refused_quickly() {
        let mut p = vec![0u8; 4];
        p.extend_from_slice(&i32::MAX.to_le_bytes());
        let mut b = Vec::new();
        assert!(decode_frame(Version::V3_1, &p, &mut b).is_err());
        p[4..8].copy_from_slice(&(-1i32).to_le_bytes());
        assert!(decode_frame(Version::V3_1, &p, &mut b).is_err());
        assert!(split_packet(&vec![0u8; MAX_PACKET + 1]).is_err());
    }

    #[test]
    fn fuzz_random_buffers_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let seeds = [frame(Version::V3_1), frame(Version::V4_1)];
        let mut bodies = Vec::new();
        let mut decoded = 0;
        for i in 0..6000 {
            let b: Vec<u8> = if i % 2 == 0 {
                let n = rng.random_range(0..400);
                (0..n).map(|_| rng.random()).collect()
            } else {
                let mut v = seeds[i % 4 / 2].clone();
                for _ in 0..rng.random_range(1..4) {
                    let k = rng.random_range(0..v.len());
                    v[k] = rng.random();
                }
                v
            };
            let payload = match split_packet(&b) {
                Ok((_, p)) => p,
                Err(_) => &b[..b.len().min(b.len())],
            };
            for v in [Version::V3_1, Version::V4_1] {
                if decode_frame(v, payload, &mut bodies).is_ok() {
                    decoded += 1;
                }
                let _ = decode_model_defs(v, payload);
            }
            let _ = ServerInfo::decode(payload);
        }
        assert!(decoded > 0, "some mutated frames still decode");
    }
}
