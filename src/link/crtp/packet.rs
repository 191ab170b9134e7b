//! Pure CRTP codecs on byte slices: the packets the gateway sends a Crazyflie, and the
//! decoder the simulated Crazyflie uses to read them.
//!
//! A CRTP packet is one header byte `(port << 4) | (3 << 2) | channel` followed by up to
//! 30 little-endian data bytes. The `3 << 2` link bits are what cflib's `CRTPPacket`
//! always sets (bootloader legacy); the decoder ignores them. Layouts follow cflib
//! (`commander.py`, `high_level_commander.py`, `localization.py`); the packed external
//! position layout follows the firmware's `CRTP_PORT_LOCALIZATION` channel 2
//! (`struct { u8 id; i16 x, y, z; }` in millimetres). No sockets, no clocks here.

/// Largest CRTP payload (bytes after the header).
pub const MAX_DATA: usize = 30;
/// Largest whole packet (header + payload).
pub const MAX_PACKET: usize = MAX_DATA + 1;

/// CRTP ports used here (cflib `CRTPPort`).
pub mod port {
    pub const LOCALIZATION: u8 = 0x06;
    pub const COMMANDER_GENERIC: u8 = 0x07;
    pub const SETPOINT_HL: u8 = 0x08;
    pub const SUPERVISOR: u8 = 0x09;
    pub const LINKCTRL: u8 = 0x0F;
}

/// Generic setpoint types (port 7, channel 0; cflib `commander.py`).
pub mod setpoint {
    pub const STOP: u8 = 0;
    pub const VELOCITY_WORLD_LEGACY: u8 = 1;
    pub const POSITION: u8 = 7;
    pub const VELOCITY_WORLD: u8 = 8;
    pub const HOVER: u8 = 10;
    /// Port 7 channel 1 meta command.
    pub const META_NOTIFY_SETPOINT_STOP: u8 = 0;
}

/// High-level commander commands (port 8; cflib `high_level_commander.py`).
pub mod hl {
    pub const STOP: u8 = 3;
    pub const TAKEOFF_2: u8 = 7;
    pub const LAND_2: u8 = 8;
    pub const GO_TO_2: u8 = 12;
}

/// Localization channels and generic-channel types (port 6; cflib `localization.py`).
pub mod loc {
    pub const POSITION_CH: u8 = 0;
    pub const GENERIC_CH: u8 = 1;
    pub const PACKED_POSITION_CH: u8 = 2;
    pub const EMERGENCY_STOP: u8 = 3;
    pub const EMERGENCY_STOP_WATCHDOG: u8 = 4;
    pub const EXT_POSE: u8 = 8;
}

/// The header byte of a packet on `port`, `channel`, with cflib's link bits set.
pub const fn header(port: u8, channel: u8) -> u8 {
    ((port & 0x0F) << 4) | (3 << 2) | (channel & 0x03)
}

/// Port and channel of a header byte.
pub const fn split_header(h: u8) -> (u8, u8) {
    (h >> 4, h & 0x03)
}

fn packet(port: u8, channel: u8, data: &[&[u8]]) -> Vec<u8> {
    let mut v = Vec::with_capacity(MAX_PACKET);
    v.push(header(port, channel));
    for d in data {
        v.extend_from_slice(d);
    }
    debug_assert!(v.len() <= MAX_PACKET);
    v
}

fn f(x: f64) -> [u8; 4] {
    (x as f32).to_le_bytes()
}

/// Generic setpoint type 8: velocity in the world frame (m/s) and yaw rate (deg/s).
pub fn velocity_world(vx: f64, vy: f64, vz: f64, yaw_rate: f64) -> Vec<u8> {
    packet(
        port::COMMANDER_GENERIC,
        0,
        &[
            &[setpoint::VELOCITY_WORLD],
            &f(vx),
            &f(vy),
            &f(vz),
            &f(yaw_rate),
        ],
    )
}

/// Generic setpoint type 10: hover (vx, vy body frame m/s, yaw rate deg/s, height m).
pub fn hover(vx: f64, vy: f64, yaw_rate: f64, z: f64) -> Vec<u8> {
    packet(
        port::COMMANDER_GENERIC,
        0,
        &[&[setpoint::HOVER], &f(vx), &f(vy), &f(yaw_rate), &f(z)],
    )
}

/// Generic setpoint type 0: stop the motors.
pub fn stop_setpoint() -> Vec<u8> {
    packet(port::COMMANDER_GENERIC, 0, &[&[setpoint::STOP]])
}

/// Meta command "notify setpoint stop": low-level setpoints end, the high-level
/// commander takes over after `remain_valid_ms`.
pub fn notify_setpoint_stop(remain_valid_ms: u32) -> Vec<u8> {
    packet(
        port::COMMANDER_GENERIC,
        1,
        &[
            &[setpoint::META_NOTIFY_SETPOINT_STOP],
            &remain_valid_ms.to_le_bytes(),
        ],
    )
}

fn hl_vertical(
    cmd: u8,
    group: u8,
    height: f64,
    yaw: f64,
    use_current_yaw: bool,
    duration: f64,
) -> Vec<u8> {
    packet(
        port::SETPOINT_HL,
        0,
        &[
            &[cmd, group],
            &f(height),
            &f(yaw),
            &[use_current_yaw as u8],
            &f(duration),
        ],
    )
}

/// High-level takeoff `<BBff?f>`: to absolute `height` (m) in `duration` (s).
pub fn hl_takeoff(
    group: u8,
    height: f64,
    yaw: f64,
    use_current_yaw: bool,
    duration: f64,
) -> Vec<u8> {
    hl_vertical(hl::TAKEOFF_2, group, height, yaw, use_current_yaw, duration)
}

/// High-level land `<BBff?f>`: to absolute `height` (m) in `duration` (s).
pub fn hl_land(group: u8, height: f64, yaw: f64, use_current_yaw: bool, duration: f64) -> Vec<u8> {
    hl_vertical(hl::LAND_2, group, height, yaw, use_current_yaw, duration)
}

/// High-level stop `<BB>`: stops the trajectory and the motors.
pub fn hl_stop(group: u8) -> Vec<u8> {
    packet(port::SETPOINT_HL, 0, &[&[hl::STOP, group]])
}

/// High-level go-to (protocol ≥ 8) `<BBBBfffff>`.
pub fn hl_go_to(
    group: u8,
    relative: bool,
    linear: bool,
    pos: [f64; 3],
    yaw: f64,
    duration: f64,
) -> Vec<u8> {
    packet(
        port::SETPOINT_HL,
        0,
        &[
            &[hl::GO_TO_2, group, relative as u8, linear as u8],
            &f(pos[0]),
            &f(pos[1]),
            &f(pos[2]),
            &f(yaw),
            &f(duration),
        ],
    )
}

/// External position `<fff>` (m) on localization channel 0.
pub fn ext_pos(x: f64, y: f64, z: f64) -> Vec<u8> {
    packet(port::LOCALIZATION, loc::POSITION_CH, &[&f(x), &f(y), &f(z)])
}

/// External pose `<Bfffffff>`: position (m) and quaternion x, y, z, w.
pub fn ext_pose(pos: [f64; 3], quat: [f64; 4]) -> Vec<u8> {
    packet(
        port::LOCALIZATION,
        loc::GENERIC_CH,
        &[
            &[loc::EXT_POSE],
            &f(pos[0]),
            &f(pos[1]),
            &f(pos[2]),
            &f(quat[0]),
            &f(quat[1]),
            &f(quat[2]),
            &f(quat[3]),
        ],
    )
}

/// Emergency stop (localization generic channel, type 3).
pub fn emergency_stop() -> Vec<u8> {
    packet(
        port::LOCALIZATION,
        loc::GENERIC_CH,
        &[&[loc::EMERGENCY_STOP]],
    )
}

/// Emergency-stop watchdog refresh (localization generic channel, type 4).
pub fn emergency_stop_watchdog() -> Vec<u8> {
    packet(
        port::LOCALIZATION,
        loc::GENERIC_CH,
        &[&[loc::EMERGENCY_STOP_WATCHDOG]],
    )
}

/// Supervisor command channel (port 9) and its commands (cflib `supervisor.py`,
/// CRTP protocol ≥ 12; the localization forms above are the older, still-accepted ones).
pub mod supervisor {
    pub const COMMAND_CH: u8 = 1;
    pub const EMERGENCY_STOP: u8 = 3;
    pub const EMERGENCY_STOP_WATCHDOG: u8 = 4;
}

/// Emergency stop on the supervisor port (protocol ≥ 12).
pub fn supervisor_emergency_stop() -> Vec<u8> {
    packet(
        port::SUPERVISOR,
        supervisor::COMMAND_CH,
        &[&[supervisor::EMERGENCY_STOP]],
    )
}

/// Emergency-stop watchdog on the supervisor port (protocol ≥ 12).
pub fn supervisor_emergency_stop_watchdog() -> Vec<u8> {
    packet(
        port::SUPERVISOR,
        supervisor::COMMAND_CH,
        &[&[supervisor::EMERGENCY_STOP_WATCHDOG]],
    )
}

/// Link-control echo (port 15, channel 0): the Crazyflie sends it back.
pub fn link_echo() -> Vec<u8> {
    vec![header(port::LINKCTRL, 0)]
}

/// The null packet cflib's UDP driver probes with.
pub const NULL_PROBE: u8 = 0xFF;

/// One drone's position in a packed external-position packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PackedPosition {
    /// The Crazyflie's id (last byte of its radio address by convention).
    pub id: u8,
    /// Position, metres (sent as millimetres, saturated to ±32.767 m).
    pub position: [f64; 3],
}

/// Items per packed external-position packet (4 × 7 bytes ≤ 30).
pub const PACKED_PER_PACKET: usize = 4;

fn mm(m: f64) -> i16 {
    // `as` saturates and maps NaN to 0: never panics on odd input.
    (m * 1000.0).round() as i16
}

/// Packed external positions (localization channel 2), at most four per packet: as many
/// packets as `items` needs, in order. No items, no packets.
pub fn packed_ext_pos(items: &[PackedPosition]) -> Vec<Vec<u8>> {
    items
        .chunks(PACKED_PER_PACKET)
        .map(|chunk| {
            let mut v = vec![header(port::LOCALIZATION, loc::PACKED_POSITION_CH)];
            for it in chunk {
                v.push(it.id);
                for c in it.position {
                    v.extend_from_slice(&mm(c).to_le_bytes());
                }
            }
            v
        })
        .collect()
}

/// A packet the simulated Crazyflie understands, decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Incoming {
    /// Type 8 velocity-world setpoint.
    VelocityWorld {
        v: [f32; 3],
        yaw_rate: f32,
    },
    /// Type 10 hover setpoint (vx, vy body frame).
    Hover {
        vx: f32,
        vy: f32,
        yaw_rate: f32,
        z: f32,
    },
    /// Type 0 stop setpoint.
    Stop,
    /// Another generic setpoint type (legacy, position, full state...): accepted, ignored.
    OtherSetpoint {
        kind: u8,
    },
    /// Port 7 channel 1: hand control back to the high-level commander.
    NotifySetpointStop {
        remain_valid_ms: u32,
    },
    HlTakeoff {
        group: u8,
        height: f32,
        yaw: f32,
        use_current_yaw: bool,
        duration: f32,
    },
    HlLand {
        group: u8,
        height: f32,
        yaw: f32,
        use_current_yaw: bool,
        duration: f32,
    },
    HlStop {
        group: u8,
    },
    HlGoTo {
        group: u8,
        relative: bool,
        linear: bool,
        pos: [f32; 3],
        yaw: f32,
        duration: f32,
    },
    /// Another high-level command: accepted, ignored.
    HlOther {
        cmd: u8,
    },
    ExtPos {
        pos: [f32; 3],
    },
    ExtPose {
        pos: [f32; 3],
        quat: [f32; 4],
    },
    PackedExtPos {
        items: Vec<(u8, [i16; 3])>,
    },
    EmergencyStop,
    EmergencyStopWatchdog,
    /// Another localization generic-channel type: accepted, ignored.
    LocOther {
        kind: u8,
    },
    /// Link-control echo: answer with the same bytes.
    Echo,
    /// The 0xFF null packet / probe.
    Null,
    /// A well-formed packet on a port or channel the sim does not handle.
    Unhandled {
        port: u8,
        channel: u8,
    },
}

/// Why a buffer is not a packet the sim accepts.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("empty datagram")]
    Empty,
    #[error("packet of {len} bytes is longer than CRTP's {MAX_PACKET}")]
    TooLong { len: usize },
    #[error("{what}: {got} data bytes, expected {want}")]
    BadLength {
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("port {port} channel {channel}: no type byte")]
    NoType { port: u8, channel: u8 },
}

fn f32_at(d: &[u8], i: usize) -> f32 {
    // Callers check the length first; a short slice decodes as NaN rather than panicking.
    d.get(i..i + 4)
        .and_then(|b| <[u8; 4]>::try_from(b).ok())
        .map(f32::from_le_bytes)
        .unwrap_or(f32::NAN)
}

fn i16_at(d: &[u8], i: usize) -> i16 {
    d.get(i..i + 2)
        .and_then(|b| <[u8; 2]>::try_from(b).ok())
        .map(i16::from_le_bytes)
        .unwrap_or(0)
}

fn byte_at(d: &[u8], i: usize) -> u8 {
    d.get(i).copied().unwrap_or(0)
}

fn want(what: &'static str, d: &[u8], n: usize) -> Result<(), DecodeError> {
    if d.len() == n {
        Ok(())
    } else {
        Err(DecodeError::BadLength {
            what,
            got: d.len(),
            want: n,
        })
    }
}

/// Decodes one CRTP packet (a whole UDP datagram or radio payload). Known types must have
/// exactly their layout's length.
pub fn decode(buf: &[u8]) -> Result<Incoming, DecodeError> {
    let (&h, d) = buf.split_first().ok_or(DecodeError::Empty)?;
    if buf.len() > MAX_PACKET {
        return Err(DecodeError::TooLong { len: buf.len() });
    }
    if h == NULL_PROBE && d.is_empty() {
        return Ok(Incoming::Null);
    }
    let (port, channel) = split_header(h);
    let kind = || {
        d.first()
            .copied()
            .ok_or(DecodeError::NoType { port, channel })
    };
    Ok(match (port, channel) {
        (port::COMMANDER_GENERIC, 0) => match kind()? {
            setpoint::VELOCITY_WORLD => {
                want("velocity-world setpoint", d, 17)?;
                Incoming::VelocityWorld {
                    v: [f32_at(d, 1), f32_at(d, 5), f32_at(d, 9)],
                    yaw_rate: f32_at(d, 13),
                }
            }
            setpoint::HOVER => {
                want("hover setpoint", d, 17)?;
                Incoming::Hover {
                    vx: f32_at(d, 1),
                    vy: f32_at(d, 5),
                    yaw_rate: f32_at(d, 9),
                    z: f32_at(d, 13),
                }
            }
            setpoint::STOP => {
                want("stop setpoint", d, 1)?;
                Incoming::Stop
            }
            other => Incoming::OtherSetpoint { kind: other },
        },
        (port::COMMANDER_GENERIC, 1) => match kind()? {
            setpoint::META_NOTIFY_SETPOINT_STOP => {
                want("notify-setpoint-stop", d, 5)?;
                let ms = d
                    .get(1..5)
                    .and_then(|b| <[u8; 4]>::try_from(b).ok())
                    .map(u32::from_le_bytes)
                    .unwrap_or(0);
                Incoming::NotifySetpointStop {
                    remain_valid_ms: ms,
                }
            }
            other => Incoming::OtherSetpoint { kind: other },
        },
        (port::SETPOINT_HL, 0) => match kind()? {
            c @ (hl::TAKEOFF_2 | hl::LAND_2) => {
                want("high-level takeoff/land", d, 15)?;
                let (group, height, yaw) = (byte_at(d, 1), f32_at(d, 2), f32_at(d, 6));
                let use_current_yaw = byte_at(d, 10) != 0;
                let duration = f32_at(d, 11);
                if c == hl::TAKEOFF_2 {
                    Incoming::HlTakeoff {
                        group,
                        height,
                        yaw,
                        use_current_yaw,
                        duration,
                    }
                } else {
                    Incoming::HlLand {
                        group,
                        height,
                        yaw,
                        use_current_yaw,
                        duration,
                    }
                }
            }
            hl::STOP => {
                want("high-level stop", d, 2)?;
                Incoming::HlStop {
                    group: byte_at(d, 1),
                }
            }
            hl::GO_TO_2 => {
                want("high-level go-to", d, 24)?;
                Incoming::HlGoTo {
                    group: byte_at(d, 1),
                    relative: byte_at(d, 2) != 0,
                    linear: byte_at(d, 3) != 0,
                    pos: [f32_at(d, 4), f32_at(d, 8), f32_at(d, 12)],
                    yaw: f32_at(d, 16),
                    duration: f32_at(d, 20),
                }
            }
            cmd => Incoming::HlOther { cmd },
        },
        (port::LOCALIZATION, loc::POSITION_CH) => {
            want("external position", d, 12)?;
            Incoming::ExtPos {
                pos: [f32_at(d, 0), f32_at(d, 4), f32_at(d, 8)],
            }
        }
        (port::LOCALIZATION, loc::GENERIC_CH) => match kind()? {
            loc::EMERGENCY_STOP => {
                want("emergency stop", d, 1)?;
                Incoming::EmergencyStop
            }
            loc::EMERGENCY_STOP_WATCHDOG => {
                want("emergency-stop watchdog", d, 1)?;
                Incoming::EmergencyStopWatchdog
            }
            loc::EXT_POSE => {
                want("external pose", d, 29)?;
                Incoming::ExtPose {
                    pos: [f32_at(d, 1), f32_at(d, 5), f32_at(d, 9)],
                    quat: [f32_at(d, 13), f32_at(d, 17), f32_at(d, 21), f32_at(d, 25)],
                }
            }
            other => Incoming::LocOther { kind: other },
        },
        (port::LOCALIZATION, loc::PACKED_POSITION_CH) => {
            if d.is_empty() || d.len() % 7 != 0 {
                return Err(DecodeError::BadLength {
                    what: "packed external positions",
                    got: d.len(),
                    want: 7 * (d.len() / 7).max(1),
                });
            }
            let items = d
                .chunks_exact(7)
                .map(|c| (byte_at(c, 0), [i16_at(c, 1), i16_at(c, 3), i16_at(c, 5)]))
                .collect();
            Incoming::PackedExtPos { items }
        }
        (port::SUPERVISOR, supervisor::COMMAND_CH) => match kind()? {
            supervisor::EMERGENCY_STOP => {
                want("supervisor emergency stop", d, 1)?;
                Incoming::EmergencyStop
            }
            supervisor::EMERGENCY_STOP_WATCHDOG => {
                want("supervisor emergency-stop watchdog", d, 1)?;
                Incoming::EmergencyStopWatchdog
            }
            _ => Incoming::Unhandled { port, channel },
        },
        (port::LINKCTRL, 0) => Incoming::Echo,
        (port, channel) => Incoming::Unhandled { port, channel },
    })
}

/// Whether `buf` has the shape of a CRTP packet at all (1..=31 bytes): what the gateway
/// accepts from a drone, whose replies it does not otherwise interpret.
pub fn well_formed(buf: &[u8]) -> bool {
    !buf.is_empty() && buf.len() <= MAX_PACKET
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    // Golden bytes are written out by hand from cflib's struct formats:
    // 1.0f32 = 00 00 80 3f, 0.5 = 00 00 00 3f, -0.25 = 00 00 80 be, 2.0 = 00 00 00 40.

    #[test]
    fn headers_set_the_link_bits_as_cflib_does() {
        // cflib: ((port & 0x0f) << 4 | 3 << 2 | (channel & 0x03))
        assert_eq!(header(7, 0), 0x7C);
        assert_eq!(header(7, 1), 0x7D);
        assert_eq!(header(8, 0), 0x8C);
        assert_eq!(header(6, 0), 0x6C);
        assert_eq!(header(6, 1), 0x6D);
        assert_eq!(header(6, 2), 0x6E);
        assert_eq!(header(15, 0), 0xFC);
        assert_eq!(split_header(0x7D), (7, 1));
    }

    #[test]
    fn golden_generic_setpoints() {
        assert_eq!(
            velocity_world(1.0, 0.5, -0.25, 0.0),
            hex("7c 08 0000803f 0000003f 000080be 00000000")
        );
        assert_eq!(
            hover(0.5, 0.0, 0.0, 1.0),
            hex("7c 0a 0000003f 00000000 00000000 0000803f")
        );
        assert_eq!(stop_setpoint(), hex("7c 00"));
        assert_eq!(notify_setpoint_stop(100), hex("7d 00 64000000"));
    }

    #[test]
    fn golden_high_level_commands() {
        assert_eq!(
            hl_takeoff(0, 1.0, 0.0, true, 2.0),
            hex("8c 07 00 0000803f 00000000 01 00000040")
        );
        assert_eq!(
            hl_land(0, 0.0, 0.0, true, 2.0),
            hex("8c 08 00 00000000 00000000 01 00000040")
        );
        assert_eq!(hl_stop(0), hex("8c 03 00"));
        assert_eq!(
            hl_go_to(0, false, true, [1.0, 0.5, 1.0], 0.0, 2.0),
            hex("8c 0c 00 00 01 0000803f 0000003f 0000803f 00000000 00000040")
        );
    }

    #[test]
    fn golden_localization_packets() {
        assert_eq!(
            ext_pos(1.0, -0.25, 0.5),
            hex("6c 0000803f 000080be 0000003f")
        );
        assert_eq!(emergency_stop(), hex("6d 03"));
        assert_eq!(emergency_stop_watchdog(), hex("6d 04"));
        // cflib supervisor.py: header(SUPERVISOR, SUPERVISOR_CH_COMMAND), data (3,) / (4,).
        assert_eq!(supervisor_emergency_stop(), hex("9d 03"));
        assert_eq!(supervisor_emergency_stop_watchdog(), hex("9d 04"));
        assert_eq!(link_echo(), hex("fc"));
        let p = ext_pose([1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(
            p,
            hex("6d 08 0000803f 00000000 0000003f 00000000 00000000 00000000 0000803f")
        );
    }

    #[test]
    fn golden_packed_external_positions() {
        // id 1 at (1.0, -0.5, 0.25) m = (1000, -500, 250) mm = e803 0cfe fa00.
        let items: Vec<PackedPosition> = (1..=5)
            .map(|id| PackedPosition {
                id,
                position: [1.0, -0.5, 0.25],
            })
            .collect();
        let pk = packed_ext_pos(&items);
        assert_eq!(pk.len(), 2, "five items take two packets");
        let one = "e803 0cfe fa00";
        assert_eq!(
            pk[0],
            hex(&format!("6e 01 {one} 02 {one} 03 {one} 04 {one}"))
        );
        assert_eq!(pk[1], hex(&format!("6e 05 {one}")));
        assert!(pk[0].len() <= MAX_PACKET);
        // Saturation, NaN and rounding never panic.
        let odd = packed_ext_pos(&[PackedPosition {
            id: 9,
            position: [1e9, f64::NAN, -0.0004],
        }]);
        assert_eq!(odd[0], hex("6e 09 ff7f 0000 0000"));
        assert!(packed_ext_pos(&[]).is_empty());
    }

    #[test]
    fn decodes_every_packet_the_sim_accepts() {
        assert_eq!(
            decode(&velocity_world(1.0, 0.5, -0.25, 0.0)),
            Ok(Incoming::VelocityWorld {
                v: [1.0, 0.5, -0.25],
                yaw_rate: 0.0
            })
        );
        assert_eq!(
            decode(&hover(0.5, 0.0, 0.0, 1.0)),
            Ok(Incoming::Hover {
                vx: 0.5,
                vy: 0.0,
                yaw_rate: 0.0,
                z: 1.0
            })
        );
        assert_eq!(decode(&stop_setpoint()), Ok(Incoming::Stop));
        assert_eq!(
            decode(&notify_setpoint_stop(250)),
            Ok(Incoming::NotifySetpointStop {
                remain_valid_ms: 250
            })
        );
        assert_eq!(
            decode(&hl_takeoff(0, 1.0, 0.0, true, 2.0)),
            Ok(Incoming::HlTakeoff {
                group: 0,
                height: 1.0,
                yaw: 0.0,
                use_current_yaw: true,
                duration: 2.0
            })
        );
        assert_eq!(
            decode(&hl_land(0, 0.0, 0.0, false, 2.0)),
            Ok(Incoming::HlLand {
                group: 0,
                height: 0.0,
                yaw: 0.0,
                use_current_yaw: false,
                duration: 2.0
            })
        );
        assert_eq!(decode(&hl_stop(3)), Ok(Incoming::HlStop { group: 3 }));
        assert_eq!(
            decode(&hl_go_to(0, true, false, [1.0, 0.5, 1.0], 0.0, 2.0)),
            Ok(Incoming::HlGoTo {
                group: 0,
                relative: true,
                linear: false,
                pos: [1.0, 0.5, 1.0],
                yaw: 0.0,
                duration: 2.0
            })
        );
        assert_eq!(
            decode(&ext_pos(1.0, -0.25, 0.5)),
            Ok(Incoming::ExtPos {
                pos: [1.0, -0.25, 0.5]
            })
        );
        assert!(matches!(
            decode(&ext_pose([1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0])),
            Ok(Incoming::ExtPose { .. })
        ));
        assert_eq!(decode(&emergency_stop()), Ok(Incoming::EmergencyStop));
        assert_eq!(
            decode(&emergency_stop_watchdog()),
            Ok(Incoming::EmergencyStopWatchdog)
        );
        assert_eq!(
            decode(&supervisor_emergency_stop()),
            Ok(Incoming::EmergencyStop)
        );
        assert_eq!(
            decode(&supervisor_emergency_stop_watchdog()),
            Ok(Incoming::EmergencyStopWatchdog)
        );
        assert_eq!(decode(&link_echo()), Ok(Incoming::Echo));
        assert_eq!(decode(&[0xFF]), Ok(Incoming::Null));
        let packed = packed_ext_pos(&[PackedPosition {
            id: 7,
            position: [1.0, -0.5, 0.25],
        }]);
        assert_eq!(
            decode(&packed[0]),
            Ok(Incoming::PackedExtPos {
                items: vec![(7, [1000, -500, 250])]
            })
        );
        // Legacy velocity (type 1) and position (type 7) are accepted but not acted on.
        assert_eq!(
            decode(&hex("7c 01 00000000")),
            Ok(Incoming::OtherSetpoint { kind: 1 })
        );
        assert_eq!(
            decode(&hex("3c 00")),
            Ok(Incoming::Unhandled {
                port: 3,
                channel: 0
            })
        );
        // The decoder ignores the link bits (crazyflie-link's Packet::new leaves them 0).
        assert_eq!(decode(&hex("70 00")), Ok(Incoming::Stop));
    }

    #[test]
    fn every_strict_prefix_of_a_valid_packet_is_rejected() {
        let valid = [
            velocity_world(1.0, 0.5, -0.25, 0.0),
            hover(0.5, 0.0, 0.0, 1.0),
            stop_setpoint(),
            notify_setpoint_stop(100),
            hl_takeoff(0, 1.0, 0.0, true, 2.0),
            hl_land(0, 0.0, 0.0, true, 2.0),
            hl_stop(0),
            hl_go_to(0, false, true, [1.0, 0.5, 1.0], 0.0, 2.0),
            ext_pos(1.0, -0.25, 0.5),
            ext_pose([1.0, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]),
            emergency_stop(),
            emergency_stop_watchdog(),
            supervisor_emergency_stop(),
            supervisor_emergency_stop_watchdog(),
            packed_ext_pos(&[PackedPosition {
                id: 1,
                position: [1.0, 2.0, 3.0],
            }])
            .remove(0),
        ];
        for pk in &valid {
            assert!(decode(pk).is_ok(), "{pk:02x?}");
            for n in 0..pk.len() {
                assert!(
                    decode(&pk[..n]).is_err(),
                    "prefix {n} of {pk:02x?} accepted"
                );
            }
            // One byte too many is rejected as well (exact layouts).
            let mut long = pk.clone();
            long.push(0);
            assert!(decode(&long).is_err(), "{long:02x?} accepted");
        }
    }

    #[test]
    fn random_and_oversized_buffers_never_panic() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0xC0FFEE);
        let mut rejected = 0;
        for _ in 0..20_000 {
            let len = rng.random_range(0..40usize);
            let mut buf: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            // Bias towards the ports the sim cares about.
            if let Some(h) = buf.first_mut() {
                if rng.random_bool(0.7) {
                    *h = header(rng.random_range(6..=8), rng.random_range(0..3));
                }
            }
            if decode(&buf).is_err() {
                rejected += 1;
            }
        }
        assert!(rejected > 5_000, "only {rejected} rejected");
        assert_eq!(decode(&[0x7C; 64]), Err(DecodeError::TooLong { len: 64 }));
        assert_eq!(decode(&[]), Err(DecodeError::Empty));
        assert!(!well_formed(&[]) && !well_formed(&[0; 32]) && well_formed(&[0xFC]));
    }
}
