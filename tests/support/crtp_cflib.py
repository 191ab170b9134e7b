#!/usr/bin/env python3
"""The real peer for dacoop's CRTP interop tests: PyPI `cflib`.

Modes:
  decode   read a JSON list of hex CRTP packets (as captured from dacoop's CrtpLink) on
           stdin; parse each with cflib's CRTPPacket, decode it with cflib's port/type
           constants and struct layouts, then re-encode the decoded values with cflib's
           OWN sender (Commander, HighLevelCommander, Localization) and report whether the
           bytes are identical. Prints a JSON list.
  drive    `drive PORT SECONDS`: open udp://127.0.0.1:PORT with cflib's own UDP driver,
           check the link echo is answered, then stream cflib hover setpoints
           (vx 0.3 m/s, height 0.5 m) and external positions for SECONDS. Prints JSON.
  connect  `connect PORT`: cflib's full `Crazyflie` object (SyncCrazyflie) on
           udp://127.0.0.1:PORT, connected until all parameters are read; then a log
           block of supervisor.info and pm.vbat (SyncLogger) on the ground, after a
           high-level takeoff, and after an emergency stop; and a parameter write read
           back. Prints JSON: the TOCs, parameter values and the samples.
"""
import json
import struct
import sys
import time
import warnings

import cflib.crtp
from cflib.crazyflie import commander as cmd_mod
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.localization import Localization
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

warnings.simplefilter('ignore', DeprecationWarning)

# Protocol 10: velocity-world type 8 (>8), go-to-2 (>=8), localization e-stop (<12).
PROTOCOL_VERSION = 10


class _Platform:
    def get_protocol_version(self):
        return PROTOCOL_VERSION


class FakeCf:
    """Just enough of cflib's Crazyflie for its senders: records or forwards packets."""

    def __init__(self, send=None):
        self.platform = _Platform()
        self.sent = []
        self._send = send

    def add_port_callback(self, port, cb):
        pass

    def send_packet(self, pk):
        self.sent.append(bytes([pk.header]) + bytes(pk.data))
        if self._send:
            self._send(pk)


def cflib_bytes(fn):
    cf = FakeCf()
    fn(cf)
    return cf.sent[-1].hex() if cf.sent else None


def decode(raw):
    pk = CRTPPacket(header=raw[0], data=raw[1:])
    d = bytes(pk.data)
    out = {'port': pk.port, 'channel': pk.channel, 'header': pk.get_header(),
           'raw_header': raw[0], 'size': pk.get_data_size(),
           'size_valid': pk.is_data_size_valid()}
    again = None
    if pk.port == CRTPPort.COMMANDER_GENERIC and pk.channel == cmd_mod.SET_SETPOINT_CHANNEL:
        kind = d[0]
        out['type'] = kind
        if kind == cmd_mod.TYPE_VELOCITY_WORLD:
            _, vx, vy, vz, yr = struct.unpack('<Bffff', d)
            out.update(kind='velocity_world', vx=vx, vy=vy, vz=vz, yaw_rate=yr)
            again = cflib_bytes(lambda cf: Commander(cf).send_velocity_world_setpoint(vx, vy, vz, yr))
        elif kind == cmd_mod.TYPE_HOVER:
            _, vx, vy, yr, z = struct.unpack('<Bffff', d)
            out.update(kind='hover', vx=vx, vy=vy, yaw_rate=yr, z=z)
            again = cflib_bytes(lambda cf: Commander(cf).send_hover_setpoint(vx, vy, yr, z))
        elif kind == cmd_mod.TYPE_STOP:
            out.update(kind='stop')
            again = cflib_bytes(lambda cf: Commander(cf).send_stop_setpoint())
    elif pk.port == CRTPPort.COMMANDER_GENERIC and pk.channel == cmd_mod.META_COMMAND_CHANNEL:
        kind, ms = struct.unpack('<BI', d)
        out['type'] = kind
        if kind == cmd_mod.TYPE_META_COMMAND_NOTIFY_SETPOINT_STOP:
            out.update(kind='notify_setpoint_stop', remain_valid_ms=ms)
            again = cflib_bytes(lambda cf: Commander(cf).send_notify_setpoint_stop(ms))
    elif pk.port == CRTPPort.SETPOINT_HL:
        c = d[0]
        out['type'] = c
        hl = HighLevelCommander
        if c in (hl.COMMAND_TAKEOFF_2, hl.COMMAND_LAND_2):
            _, group, height, yaw, use_current, duration = struct.unpack('<BBff?f', d)
            out.update(kind='takeoff' if c == hl.COMMAND_TAKEOFF_2 else 'land', group=group,
                       height=height, yaw=yaw, use_current_yaw=use_current, duration=duration)
            meth = 'takeoff' if c == hl.COMMAND_TAKEOFF_2 else 'land'
            # cflib: yaw=None means "use the current yaw".
            again = cflib_bytes(lambda cf: getattr(HighLevelCommander(cf), meth)(
                height, duration, group_mask=group, yaw=None if use_current else yaw))
        elif c == hl.COMMAND_STOP:
            _, group = struct.unpack('<BB', d)
            out.update(kind='hl_stop', group=group)
            again = cflib_bytes(lambda cf: HighLevelCommander(cf).stop(group))
        elif c == hl.COMMAND_GO_TO_2:
            _, group, rel, lin, x, y, z, yaw, dur = struct.unpack('<BBBBfffff', d)
            out.update(kind='go_to', x=x, y=y, z=z, yaw=yaw, duration=dur)
            again = cflib_bytes(lambda cf: HighLevelCommander(cf).go_to(
                x, y, z, yaw, dur, relative=bool(rel), linear=bool(lin), group_mask=group))
    elif pk.port == CRTPPort.LOCALIZATION and pk.channel == Localization.POSITION_CH:
        x, y, z = struct.unpack('<fff', d)
        out.update(kind='extpos', x=x, y=y, z=z)
        again = cflib_bytes(lambda cf: Localization(cf).send_extpos([x, y, z]))
    elif pk.port == CRTPPort.LOCALIZATION and pk.channel == Localization.GENERIC_CH:
        kind = d[0]
        out['type'] = kind
        if kind == Localization.EMERGENCY_STOP:
            out.update(kind='emergency_stop')
            again = cflib_bytes(lambda cf: Localization(cf).send_emergency_stop())
        elif kind == Localization.EMERGENCY_STOP_WATCHDOG:
            out.update(kind='emergency_stop_watchdog')
            again = cflib_bytes(lambda cf: Localization(cf).send_emergency_stop_watchdog())
        elif kind == Localization.EXT_POSE:
            v = struct.unpack('<Bfffffff', d)
            out.update(kind='extpose', pos=v[1:4], quat=v[4:8])
            again = cflib_bytes(lambda cf: Localization(cf).send_extpose(v[1:4], v[4:8]))
    elif pk.port == CRTPPort.LOCALIZATION and pk.channel == 2:
        # Packed external positions: cflib has no sender; the firmware's layout is
        # repeated {uint8 id; int16 x, y, z (mm)}.
        items = [struct.unpack('<Bhhh', d[i:i + 7]) for i in range(0, len(d), 7)]
        out.update(kind='packed_extpos', items=[list(it) for it in items])
    elif pk.port == CRTPPort.LINKCTRL:
        out.update(kind='null' if raw == b'\xff' else 'echo')
    out['cflib_bytes'] = again
    out['identical'] = again is None or again == raw.hex()
    return out


def main_decode():
    packets = json.load(sys.stdin)
    print(json.dumps([decode(bytes.fromhex(h)) for h in packets]))


def main_drive(port, seconds):
    cflib.crtp.init_drivers()
    link = cflib.crtp.get_link_driver('udp://127.0.0.1:%d' % port)
    if link is None:
        raise SystemExit('cflib found no driver for udp://')
    cf = FakeCf(send=link.send_packet)
    # Link echo (port 15, channel 0): the sim must answer.
    echo = CRTPPacket()
    echo.set_header(CRTPPort.LINKCTRL, 0)
    echo.data = b'dacoop'
    got = None
    for _ in range(10):
        link.send_packet(echo)
        got = link.receive_packet(0.2)
        if got is not None:
            break
    commander, loc = Commander(cf), Localization(cf)
    end = time.time() + seconds
    n = 0
    while time.time() < end:
        loc.send_extpos([0.0, 0.0, 0.0])
        commander.send_hover_setpoint(0.3, 0.0, 0.0, 0.5)
        n += 1
        time.sleep(0.02)
    commander.send_notify_setpoint_stop(0)
    link.close()
    print(json.dumps({'echo_port': got.port if got else None,
                      'echo_channel': got.channel if got else None,
                      'echo_data': bytes(got.data).hex() if got else None,
                      'setpoints_sent': n}))


def main_connect(port):
    import logging
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.log import LogConfig
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
    from cflib.crazyflie.syncLogger import SyncLogger
    logging.basicConfig(level=logging.ERROR)
    cflib.crtp.init_drivers()
    uri = 'udp://127.0.0.1:%d' % port
    out = {}
    deadline = time.time() + 30

    def sample(scf):
        conf = LogConfig(name='state', period_in_ms=100)
        conf.add_variable('supervisor.info', 'uint16_t')
        conf.add_variable('pm.vbat', 'float')
        with SyncLogger(scf, conf) as logger:
            for _, data, _ in logger:
                return data
        return None

    with SyncCrazyflie(uri, cf=Crazyflie(rw_cache=None)) as scf:
        scf.wait_for_params()
        cf = scf.cf
        out['protocol_version'] = cf.platform.get_protocol_version()
        out['log_toc'] = sorted('%s.%s' % (g, n) for g in cf.log.toc.toc
                                for n in cf.log.toc.toc[g])
        out['param_toc'] = sorted('%s.%s' % (g, n) for g in cf.param.toc.toc
                                  for n in cf.param.toc.toc[g])
        out['params'] = {k: cf.param.get_value(k) for k in out['param_toc']}
        out['ground'] = sample(scf)
        cf.high_level_commander.takeoff(0.5, 1.0)
        flying = None
        while time.time() < deadline:
            flying = sample(scf)
            if flying and flying['supervisor.info'] & 0x10:
                break
        out['flying'] = flying
        cf.supervisor.send_emergency_stop()
        stopped = None
        while time.time() < deadline:
            stopped = sample(scf)
            if stopped and stopped['supervisor.info'] & 0x40:
                break
        out['stopped'] = stopped
        cf.param.set_value('stabilizer.controller', 2)
        written = None
        while time.time() < deadline:
            written = cf.param.get_value('stabilizer.controller')
            if written == '2':
                break
            time.sleep(0.05)
        out['written'] = written
    print(json.dumps(out))


if __name__ == '__main__':
    if len(sys.argv) >= 2 and sys.argv[1] == 'decode':
        main_decode()
    elif len(sys.argv) >= 4 and sys.argv[1] == 'drive':
        main_drive(int(sys.argv[2]), float(sys.argv[3]))
    elif len(sys.argv) >= 3 and sys.argv[1] == 'connect':
        main_connect(int(sys.argv[2]))
    else:
        raise SystemExit(__doc__)
