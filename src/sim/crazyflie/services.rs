//! The simulated Crazyflie's services beyond flight, as crazyflie-firmware serves them to
//! cflib and crazyflie-lib: the link service's source string, the platform's protocol
//! version, the memory list (empty), and the log and parameter subsystems with their
//! tables of contents (TOC protocol v2), log blocks and parameter reads and writes.
//! Pure: bytes in, bytes out, simulated time passed in.
//!
//! Layouts (cflib `toc.py`, `log.py`, `param.py`, `mem/__init__.py`,
//! `platformservice.py`; crazyflie-lib `crtp_utils.rs`, `log.rs`, `param.rs`):
//! - TOC, channel 0 of the log (5) and param (2) ports: `[3]` → `[3, u16 count, u32 crc,
//!   u8 max blocks, u8 max ops]`; `[2, u16 id]` → `[2, u16 id, type, "group\0name\0"]`.
//! - Log control, channel 1: create `[6, block, (type, u16 id)*]`, append `[7, ...]`,
//!   delete `[2, block]`, start `[3, block, period in 10 ms]`, stop `[4, block]`, reset
//!   `[5]`; every reply is `[cmd, block, errno]`. Data, channel 2: `[block, u24 ms,
//!   values...]`, each value in the type its variable is fetched as (the low nibble of
//!   its type byte; 0 = the TOC's).
//! - Param read, channel 1: `[u16 id]` → `[u16 id, 0, value]` (or `[u16 id, ENOENT]`);
//!   write, channel 2: `[u16 id, value]` → the same bytes back once applied.

use std::collections::BTreeMap;

use crate::link::crtp::packet::header;

/// The protocol version it reports (crazyflie-lib 0.8 wants 12 or 13; cflib uses TOC v2
/// from 4).
pub const PROTOCOL_VERSION: u8 = 12;
/// Log blocks it holds at once, and variables across them (the firmware's limits).
pub const MAX_BLOCKS: usize = 16;
pub const MAX_OPS: usize = 128;

const PORT_PARAM: u8 = 0x02;
const PORT_MEM: u8 = 0x04;
const PORT_LOG: u8 = 0x05;
const PORT_PLATFORM: u8 = 0x0D;
const PORT_LINK: u8 = 0x0F;

const ENOENT: u8 = 2;
const E2BIG: u8 = 7;
const ENOEXEC: u8 = 8;
const ENOMEM: u8 = 12;
const EEXIST: u8 = 17;
const EINVAL: u8 = 22;

/// Log variable types (the log TOC's numbering).
mod log_type {
    pub const U8: u8 = 1;
    pub const U16: u8 = 2;
    pub const U32: u8 = 3;
    pub const I8: u8 = 4;
    pub const I16: u8 = 5;
    pub const I32: u8 = 6;
    pub const F32: u8 = 7;
}

/// Parameter type byte of a read-write `uint8_t` (the param TOC's numbering).
const PARAM_U8: u8 = 0x08;

/// The log TOC: group, name, type.
pub const LOG_TOC: [(&str, &str, u8); 3] = [
    ("supervisor", "info", log_type::U16),
    ("pm", "vbat", log_type::F32),
    ("stateEstimate", "z", log_type::F32),
];

/// The parameter TOC: group, name, default (all read-write `uint8_t`).
pub const PARAM_TOC: [(&str, &str, u8); 3] = [
    ("commander", "enHighLevel", 1),
    ("stabilizer", "estimator", 2),
    ("stabilizer", "controller", 1),
];

/// What the log variables read now, in [`LOG_TOC`] order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub supervisor_info: u16,
    pub vbat: f32,
    pub z: f32,
}

impl Sample {
    fn value(&self, id: u16) -> f64 {
        match id {
            0 => f64::from(self.supervisor_info),
            1 => f64::from(self.vbat),
            _ => f64::from(self.z),
        }
    }
}

#[derive(Debug, Clone)]
struct Block {
    /// TOC id and the type it is fetched as.
    vars: Vec<(u16, u8)>,
    /// Period (s) once started.
    period: Option<f64>,
    next_at: f64,
}

/// Log blocks and parameter values.
#[derive(Debug, Clone)]
pub struct Services {
    blocks: BTreeMap<u8, Block>,
    params: Vec<u8>,
}

impl Default for Services {
    fn default() -> Self {
        Services {
            blocks: BTreeMap::new(),
            params: PARAM_TOC.iter().map(|p| p.2).collect(),
        }
    }
}

fn size_of(t: u8) -> Option<usize> {
    match t {
        log_type::U8 | log_type::I8 => Some(1),
        log_type::U16 | log_type::I16 => Some(2),
        log_type::U32 | log_type::I32 | log_type::F32 => Some(4),
        _ => None,
    }
}

fn encode(t: u8, v: f64) -> Vec<u8> {
    match t {
        log_type::U8 => vec![v.clamp(0.0, 255.0) as u8],
        log_type::U16 => (v.clamp(0.0, 65535.0) as u16).to_le_bytes().to_vec(),
        log_type::U32 => (v.max(0.0) as u32).to_le_bytes().to_vec(),
        log_type::I8 => vec![(v.clamp(-128.0, 127.0) as i8) as u8],
        log_type::I16 => (v as i16).to_le_bytes().to_vec(),
        log_type::I32 => (v as i32).to_le_bytes().to_vec(),
        _ => (v as f32).to_le_bytes().to_vec(),
    }
}

fn u16_at(d: &[u8], i: usize) -> Option<u16> {
    d.get(i..i + 2)
        .and_then(|b| <[u8; 2]>::try_from(b).ok())
        .map(u16::from_le_bytes)
}

fn packet(port: u8, channel: u8, data: &[u8]) -> Vec<u8> {
    let mut v = vec![header(port, channel)];
    v.extend_from_slice(data);
    v
}

/// A TOC's CRC (any value that changes with the TOC serves; cflib and crazyflie-lib
/// use it only as a cache key).
fn toc_crc(entries: &[(&str, &str, u8)]) -> u32 {
    entries.iter().fold(0x811C_9DC5u32, |h, (g, n, t)| {
        g.bytes()
            .chain(n.bytes())
            .chain([*t])
            .fold(h, |h, b| (h ^ u32::from(b)).wrapping_mul(0x0100_0193))
    })
}

/// The reply to a TOC request on `port`, channel 0.
fn toc_reply(port: u8, d: &[u8], entries: &[(&str, &str, u8)]) -> Option<Vec<u8>> {
    match d.first()? {
        3 => {
            let mut r = vec![3];
            r.extend_from_slice(&(entries.len() as u16).to_le_bytes());
            r.extend_from_slice(&toc_crc(entries).to_le_bytes());
            r.extend_from_slice(&[MAX_BLOCKS as u8, MAX_OPS as u8]);
            Some(packet(port, 0, &r))
        }
        2 => {
            let id = u16_at(d, 1)?;
            let (group, name, t) = entries.get(usize::from(id))?;
            let mut r = vec![2];
            r.extend_from_slice(&id.to_le_bytes());
            r.push(*t);
            for s in [group, name] {
                r.extend_from_slice(s.as_bytes());
                r.push(0);
            }
            Some(packet(port, 0, &r))
        }
        _ => None,
    }
}

impl Services {
    /// Whether a packet on `port`, `channel` is one of these services'.
    pub fn serves(port: u8, channel: u8) -> bool {
        matches!(port, PORT_PARAM | PORT_MEM | PORT_LOG | PORT_PLATFORM)
            || (port == PORT_LINK && channel == 1)
    }

    /// Handles one packet's data on `port`, `channel` at simulated time `now` (s); returns
    /// the replies (none for requests it does not answer).
    pub fn handle(&mut self, port: u8, channel: u8, d: &[u8], now: f64) -> Vec<Vec<u8>> {
        let reply = match (port, channel) {
            // cflib's first question: the link service's source string.
            (PORT_LINK, 1) => {
                let mut r = b"Bitcraze Crazyflie".to_vec();
                r.resize(30, 0);
                Some(packet(PORT_LINK, 1, &r))
            }
            (PORT_PLATFORM, 1) => match d.first() {
                Some(0) => Some(packet(PORT_PLATFORM, 1, &[0, PROTOCOL_VERSION])),
                Some(1) => {
                    let mut r = vec![1];
                    r.extend_from_slice(b"dacoop-sim");
                    Some(packet(PORT_PLATFORM, 1, &r))
                }
                _ => None,
            },
            (PORT_MEM, 0) => match d.first() {
                Some(1) => Some(packet(PORT_MEM, 0, &[1, 0])),
                _ => None,
            },
            (PORT_LOG, 0) => toc_reply(PORT_LOG, d, &LOG_TOC),
            (PORT_PARAM, 0) => {
                let toc: Vec<(&str, &str, u8)> = PARAM_TOC
                    .iter()
                    .map(|(g, n, _)| (*g, *n, PARAM_U8))
                    .collect();
                toc_reply(PORT_PARAM, d, &toc)
            }
            (PORT_LOG, 1) => self.log_control(d, now),
            (PORT_PARAM, 1) => u16_at(d, 0).filter(|_| d.len() == 2).map(|id| {
                let mut r = id.to_le_bytes().to_vec();
                match self.params.get(usize::from(id)) {
                    Some(v) => r.extend_from_slice(&[0, *v]),
                    None => r.push(ENOENT),
                }
                packet(PORT_PARAM, 1, &r)
            }),
            (PORT_PARAM, 2) => {
                let param = u16_at(d, 0).and_then(|id| self.params.get_mut(usize::from(id)));
                match (param, d.get(2..)) {
                    (Some(v), Some(&[new])) => {
                        *v = new;
                        Some(packet(PORT_PARAM, 2, d))
                    }
                    _ => None,
                }
            }
            _ => None,
        };
        reply.into_iter().collect()
    }

    fn log_control(&mut self, d: &[u8], now: f64) -> Option<Vec<u8>> {
        let cmd = *d.first()?;
        let id = d.get(1).copied().unwrap_or(0);
        let err = match cmd {
            6 | 7 => self.add_vars(cmd == 6, id, d.get(2..).unwrap_or_default()),
            2 => match self.blocks.remove(&id) {
                Some(_) => 0,
                None => ENOENT,
            },
            3 => match (self.blocks.get_mut(&id), d.get(2)) {
                (Some(b), Some(&p)) if p > 0 => {
                    b.period = Some(f64::from(p) * 0.01);
                    b.next_at = now;
                    0
                }
                (Some(_), _) => EINVAL,
                (None, _) => ENOENT,
            },
            4 => match self.blocks.get_mut(&id) {
                Some(b) => {
                    b.period = None;
                    0
                }
                None => ENOENT,
            },
            5 => {
                self.blocks.clear();
                0
            }
            _ => ENOEXEC,
        };
        Some(packet(PORT_LOG, 1, &[cmd, id, err]))
    }

    /// Creates (`create`) or appends to block `id` the variables `items`
    /// (`type, u16 id` each); returns the errno.
    fn add_vars(&mut self, create: bool, id: u8, items: &[u8]) -> u8 {
        if !items.len().is_multiple_of(3) {
            return EINVAL;
        }
        let mut vars = Vec::new();
        for it in items.chunks_exact(3) {
            let (t, var) = (it[0], u16::from_le_bytes([it[1], it[2]]));
            let Some((_, _, toc_type)) = LOG_TOC.get(usize::from(var)) else {
                return ENOENT;
            };
            let fetch = match t & 0x0F {
                0 => *toc_type,
                f => f,
            };
            if size_of(fetch).is_none() {
                return EINVAL;
            }
            vars.push((var, fetch));
        }
        let ops: usize = self.blocks.values().map(|b| b.vars.len()).sum();
        if ops + vars.len() > MAX_OPS {
            return ENOMEM;
        }
        if create {
            if self.blocks.contains_key(&id) {
                return EEXIST;
            }
            if self.blocks.len() >= MAX_BLOCKS {
                return ENOMEM;
            }
            self.blocks.insert(
                id,
                Block {
                    vars: Vec::new(),
                    period: None,
                    next_at: 0.0,
                },
            );
        }
        let Some(b) = self.blocks.get_mut(&id) else {
            return ENOENT;
        };
        let size = |v: &[(u16, u8)]| v.iter().filter_map(|(_, t)| size_of(*t)).sum::<usize>();
        if size(&b.vars) + size(&vars) > 26 {
            if create {
                self.blocks.remove(&id);
            }
            return E2BIG;
        }
        b.vars.extend(vars);
        0
    }

    /// The log-data packets due at `now` (s), each started block at its period.
    pub fn due(&mut self, now: f64, sample: &Sample) -> Vec<Vec<u8>> {
        let ms = ((now * 1000.0) as u64 & 0xFF_FFFF) as u32;
        let mut out = Vec::new();
        for (id, b) in self.blocks.iter_mut() {
            let Some(period) = b.period else { continue };
            if now + 1e-9 < b.next_at {
                continue;
            }
            // In phase; after a stall, one sample and then the period from now (no burst).
            b.next_at = if b.next_at + period > now {
                b.next_at + period
            } else {
                now + period
            };
            let mut d = vec![*id];
            d.extend_from_slice(&ms.to_le_bytes()[..3]);
            for (var, t) in &b.vars {
                d.extend(encode(*t, sample.value(*var)));
            }
            out.push(packet(PORT_LOG, 2, &d));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(s: &mut Services, port: u8, ch: u8, d: &[u8]) -> Vec<u8> {
        let r = s.handle(port, ch, d, 0.0);
        assert_eq!(r.len(), 1, "{port}/{ch} {d:?}: {r:?}");
        r.into_iter().next().unwrap_or_default()
    }

    #[test]
    fn golden_toc_replies() {
        let mut s = Services::default();
        let info = one(&mut s, PORT_LOG, 0, &[3]);
        assert_eq!(&info[..4], &[0x5C, 3, 3, 0], "header, cmd, u16 count 3");
        assert_eq!(&info[8..], &[16, 128]);
        let item = one(&mut s, PORT_LOG, 0, &[2, 0, 0]);
        let mut want = vec![0x5C, 2, 0, 0, 2];
        want.extend_from_slice(b"supervisor\0info\0");
        assert_eq!(item, want);
        let item = one(&mut s, PORT_PARAM, 0, &[2, 1, 0]);
        let mut want = vec![0x2C, 2, 1, 0, 0x08];
        want.extend_from_slice(b"stabilizer\0estimator\0");
        assert_eq!(item, want);
        assert!(
            s.handle(PORT_LOG, 0, &[2, 9, 0], 0.0).is_empty(),
            "no item 9"
        );
        assert!(s.handle(PORT_LOG, 0, &[2, 9], 0.0).is_empty(), "short id");
        assert_eq!(one(&mut s, PORT_PLATFORM, 1, &[0]), vec![0xDD, 0, 12]);
        assert_eq!(one(&mut s, PORT_MEM, 0, &[1]), vec![0x4C, 1, 0]);
        let src = one(&mut s, PORT_LINK, 1, &[0]);
        assert_eq!(src.len(), 31);
        assert_eq!(&src[1..19], b"Bitcraze Crazyflie");
    }

    #[test]
    fn a_log_block_streams_its_variables_at_its_period() {
        let mut s = Services::default();
        // cflib's create: supervisor.info fetched as u16, pm.vbat as float.
        let r = one(&mut s, PORT_LOG, 1, &[6, 4, 0x22, 0, 0, 0x77, 1, 0]);
        assert_eq!(r, vec![0x5D, 6, 4, 0]);
        assert_eq!(one(&mut s, PORT_LOG, 1, &[6, 4]), vec![0x5D, 6, 4, EEXIST]);
        // crazyflie-lib's way: create empty, append one by one (type without storage).
        assert_eq!(one(&mut s, PORT_LOG, 1, &[6, 0]), vec![0x5D, 6, 0, 0]);
        assert_eq!(
            one(&mut s, PORT_LOG, 1, &[7, 0, 2, 0, 0]),
            vec![0x5D, 7, 0, 0]
        );
        assert_eq!(
            one(&mut s, PORT_LOG, 1, &[7, 0, 2, 9, 0]),
            vec![0x5D, 7, 0, ENOENT]
        );
        assert_eq!(one(&mut s, PORT_LOG, 1, &[3, 4, 10]), vec![0x5D, 3, 4, 0]);
        let sample = Sample {
            supervisor_info: 0x001B,
            vbat: 4.0,
            z: 0.5,
        };
        let pk = s.due(1.234, &sample);
        assert_eq!(pk.len(), 1, "block 0 is not started");
        // 1234 ms = 0x0004D2; 0x001B; 4.0f32 = 00 00 80 40.
        assert_eq!(
            pk[0],
            vec![0x5E, 4, 0xD2, 0x04, 0x00, 0x1B, 0x00, 0x00, 0x00, 0x80, 0x40]
        );
        assert!(s.due(1.28, &sample).is_empty(), "before its period");
        assert_eq!(s.due(1.334, &sample).len(), 1);
        assert_eq!(one(&mut s, PORT_LOG, 1, &[4, 4]), vec![0x5D, 4, 4, 0]);
        assert!(s.due(2.0, &sample).is_empty(), "stopped");
        assert_eq!(one(&mut s, PORT_LOG, 1, &[5]), vec![0x5D, 5, 0, 0]);
        assert_eq!(
            one(&mut s, PORT_LOG, 1, &[3, 4, 10]),
            vec![0x5D, 3, 4, ENOENT]
        );
        // Malformed requests get an error, never a panic.
        assert_eq!(
            one(&mut s, PORT_LOG, 1, &[6, 1, 2, 0]),
            vec![0x5D, 6, 1, EINVAL]
        );
        assert!(s.handle(PORT_LOG, 1, &[], 0.0).is_empty());
    }

    #[test]
    fn parameters_read_and_write_as_the_firmware_answers() {
        let mut s = Services::default();
        assert_eq!(one(&mut s, PORT_PARAM, 1, &[0, 0]), vec![0x2D, 0, 0, 0, 1]);
        assert_eq!(one(&mut s, PORT_PARAM, 2, &[1, 0, 1]), vec![0x2E, 1, 0, 1]);
        assert_eq!(one(&mut s, PORT_PARAM, 1, &[1, 0]), vec![0x2D, 1, 0, 0, 1]);
        assert_eq!(
            one(&mut s, PORT_PARAM, 1, &[7, 0]),
            vec![0x2D, 7, 0, ENOENT]
        );
        assert!(s.handle(PORT_PARAM, 2, &[1, 0, 1, 2], 0.0).is_empty());
        assert!(s.handle(PORT_PARAM, 1, &[1], 0.0).is_empty());
    }
}
