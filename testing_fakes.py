"""testing_fakes.py — the hardware fakes test_all.py's real-robot tests drive the backend with.

Library-level stand-ins, so that hardware.py and real_robot.py run unchanged against them: ur_rtde's
RTDEReceiveInterface / RTDEControlInterface (`FakeRTDEReceive`, `FakeRTDEControl`), a gripper driver
(`FakeGripper`), a local socket server speaking the Robotiq URCap ASCII protocol (`FakeUrcapServer`), a pymodbus
server holding the EPick registers (`FakeEpickModbus`) and the parts of pyrealsense2 the cameras use
(`FakeRealSense`). No hardware and no network beyond 127.0.0.1.
"""
import asyncio
import socket
import threading
import time

import numpy as np


# --- ur_rtde and a gripper driver ------------------------------------------------------------------------------------
class FakeRTDEReceive:
    """Same getters as rtde_receive.RTDEReceiveInterface; the pose is the fake robot's state."""

    def __init__(self, pose=(0.1, -0.4, 0.05, 3.1, 0.1, 0.0), speed=(0.0,) * 6, force=(0.0,) * 6):
        self.pose, self.speed, self.force = list(pose), list(speed), list(force)
        self.connected, self.fail_after, self.calls = True, None, 0
        self.reconnects = 0
        self.q = [0.0, -1.5, 1.5, -1.5, -1.5, 0.0]                 # joint positions, rad (elbow 1.5: not stretched)
        self.safety_mode = 1                                         # UR safety mode: 1 normal, 3 protective stop, ...
        self.safety_reads = 0

    def getActualTCPPose(self):
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise ValueError("injected receive failure")
        return list(self.pose)

    def getActualTCPSpeed(self):
        return list(self.speed)

    def getActualTCPForce(self):
        return list(self.force)

    def getActualQ(self):
        return list(self.q)

    def isConnected(self):
        return self.connected

    def getSafetyMode(self):
        self.safety_reads += 1
        return self.safety_mode

    def isProtectiveStopped(self):
        return self.safety_mode == 3

    def isEmergencyStopped(self):
        return self.safety_mode in (6, 7)

    def getRobotMode(self):
        return 7                                                     # RUNNING (a protective stop keeps it)

    def stopped(self):
        """A safety stop (any mode but 1 normal / 2 reduced): the controller holds the arm, the control script has
        stopped, and every motion command returns False until a human clears it and the script is uploaded again."""
        return self.safety_mode not in (1, 2)

    def reconnect(self):
        self.reconnects += 1
        self.connected = True
        return True

    def disconnect(self):
        self.connected = False


class FakeRTDEControl:
    """Same methods as rtde_control.RTDEControlInterface; records every call; moves the fake receive pose."""

    def __init__(self, recv):
        self.recv, self.calls, self.force_mode_results = recv, [], []
        self.frozen = False                                         # True: speed commands do not move the fake arm
        self.watchdog_hz, self.last_kick, self.kicks, self.watchdog_tripped = None, 0.0, 0, False
        self._watch = threading.Event()

    # the RTDE watchdog as ur_rtde's control script runs it: once set, kicks must come at least watchdog_hz times a
    # second, or the script stops the arm (speed zero) and refuses every command until it is uploaded again
    def setWatchdog(self, min_frequency=10.0):
        self._rec("setWatchdog", min_frequency)
        self.watchdog_hz, self.last_kick = float(min_frequency), time.monotonic()
        self._watch.set()
        threading.Thread(target=self._watchdog, daemon=True).start()
        return True

    def kickWatchdog(self):
        self.kicks += 1
        self.last_kick = time.monotonic()
        return not self.watchdog_tripped

    def _watchdog(self):
        while self._watch.is_set() and not self.watchdog_tripped:
            if time.monotonic() - self.last_kick > 1.0 / self.watchdog_hz:
                self.watchdog_tripped = True
                self.recv.speed = [0.0] * 6                         # the controller stops the arm
                self._rec("watchdog stop", time.monotonic() - self.last_kick)
            time.sleep(0.002)

    def reconnect(self):                                            # uploads the script again: watchdog unset
        self._rec("reconnect")
        self._watch.clear()
        self.watchdog_tripped, self.watchdog_hz = False, None
        return True

    def disconnect(self):
        self._rec("disconnect")
        self._watch.clear()

    def _dead(self):
        return self.recv.stopped() or self.watchdog_tripped

    def _rec(self, name, *args):
        self.calls.append((name, args))

    def names(self):
        return [c[0] for c in self.calls]

    def forceMode(self, task_frame, selection, wrench, ftype, limits):
        self._rec("forceMode", list(task_frame), list(selection), list(wrench), ftype, list(limits))
        if self._dead():
            return False
        return self.force_mode_results.pop(0) if self.force_mode_results else True

    def speedL(self, xd, acc=0.25, t=0.0):
        self._rec("speedL", list(xd), acc)
        if self._dead():
            return False
        if not self.frozen:
            self.recv.pose[2] = max(self.recv.pose[2], 0.1)
        return True

    def speedJ(self, qd, acc=0.5, t=0.0):                           # 2 cm and 10 ms of joint motion per command
        self._rec("speedJ", list(qd), acc, list(self.recv.q))
        if self._dead():
            return False
        if not self.frozen:
            self.recv.q = list(np.asarray(self.recv.q) + 0.01 * np.asarray(qd))
            self.recv.pose[2] += 0.02
        return True

    def moveL(self, pose, speed=0.25, acc=1.2, asynchronous=False):
        self._rec("moveL", list(pose), speed, acc)
        if self._dead():
            return False
        self.recv.pose = list(pose)
        return True

    def moveJ(self, q, speed=1.05, acc=1.4, asynchronous=False):
        self._rec("moveJ", list(q), speed, acc)
        return not self._dead()

    def __getattr__(self, name):        # forceModeStop, speedStop, zeroFtSensor, forceModeSetDamping, ...
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *a: (self._rec(name, *a), True)[1]


class FakeGripper:
    def __init__(self):
        self.calls, self.pressure, self.obj = [], 0.0, 3

    def grip(self):
        self.calls.append("grip")
        self.pressure, self.obj = -50.0, 2

    def release(self):
        self.calls.append("release")
        self.pressure, self.obj = 0.0, 3

    def read(self):
        return self.pressure, self.obj

    def close(self):
        self.calls.append("close")


# --- URCap socket server speaking the Robotiq ASCII protocol ---------------------------------------------------------
class FakeUrcapServer:
    """Robotiq's URCap gripper socket: newline-terminated requests; answers with NO terminator, as the URCap does
    (`ack`, `POS 50`). terminator=b"\\n" mimics a server that ends its answers with a newline; split_digits sends
    a GET answer in two packets (`POS 5`, then `0`)."""

    def __init__(self, object_present=True, terminator=b"", split_digits=False):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.vars = {"ACT": 0, "GTO": 0, "MOD": 0, "ATR": 0, "STA": 0, "OBJ": 3, "POS": 100, "PR": 0}
        self.object_present, self.mute, self.lines = object_present, False, []
        self.terminator, self.split_digits = terminator, split_digits
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        conn, _ = self.sock.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = b""
        with conn:
            while True:
                data = conn.recv(1024)
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    words = line.decode().split()
                    self.lines.append(" ".join(words))
                    if self.mute:
                        continue
                    if words[0] == "SET":
                        if "ACT 0" in line.decode():                 # deactivation resets the request
                            self.vars.update(GTO=0, ATR=0)
                        for k, v in zip(words[1::2], words[2::2]):
                            self.vars["PR" if k == "POS" else k] = int(v)
                        self._update()
                        conn.sendall(b"ack" + self.terminator)
                    elif words[0] == "GET":
                        answer = f"{words[1]} {self.vars[words[1]]}".encode() + self.terminator
                        if self.split_digits and len(answer) > len(words[1]) + 2:
                            conn.sendall(answer[:len(words[1]) + 2])          # TCP_NODELAY: two packets
                            answer = answer[len(words[1]) + 2:]
                        conn.sendall(answer)

    def _update(self):
        v = self.vars
        v["STA"] = 3 if v["ACT"] else 0
        if v["ACT"] and v["ATR"]:
            v["POS"], v["OBJ"] = 100, 3
        elif v["ACT"] and v["GTO"]:
            v["POS"], v["OBJ"] = (v["PR"], 2) if self.object_present else (98, 0)

    def close(self):
        self.sock.close()


# --- pymodbus server holding the EPick registers ---------------------------------------------------------------------
# Written from Robotiq's EPick manual (Modbus RTU register map), not from hardware.py's pack/unpack functions:
# action request, written with FC16 from 0x03E8: byte 0 = rACT bit 0, rMOD bits 1-2, rGTO bit 3, rATR bit 4;
# bytes 1-2 reserved; byte 3 = rPR (max vacuum, abs kPa); byte 4 = rSP (grip timeout, 0.1 s); byte 5 = rFR (min vacuum).
# Status, read with FC03 (read holding registers) from 0x07D0: byte 0 = gACT bit 0, gMOD bits 1-2, gGTO bit 3,
# gSTA bits 4-5, gOBJ bits 6-7; byte 1 = gVAS bits 0-1; byte 2 = gFLT (bits 0-3; kFLT in bits 4-7); byte 3 = gPR
# (echo of rPR); byte 4 = gPO (actual pressure, abs kPa); byte 5 reserved. Two bytes per register, the first byte in
# the high half. FC04 (read input registers) is refused with ILLEGAL FUNCTION: the drivers read status with FC03.
EPICK_REQUEST_ADDR = 0x03E8
EPICK_STATUS_ADDR = 0x07D0


class FakeEpickModbus:
    """EPick on Modbus RTU framing over TCP. `status` holds the manual's status fields (gACT, ..., gPO, kFLT); a write
    of the action request updates them as the gripper would (`object_present` decides a grip's outcome); a test may
    set `status` directly. `requests` keeps every decoded action request, `read_fcs` every read's function code."""

    def __init__(self, object_present=True):
        from pymodbus.framer import FramerType
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import SimData, SimDevice
        from pymodbus.simulator.simutils import DataType
        self.object_present = object_present
        self.status = {"gACT": 0, "gMOD": 0, "gGTO": 0, "gSTA": 0, "gOBJ": 3, "gVAS": 0, "gFLT": 0, "kFLT": 0,
                       "gPR": 0, "gPO": 100}
        self.requests, self.read_fcs = [], []
        values = [0] * (EPICK_STATUS_ADDR + 3 - EPICK_REQUEST_ADDR)
        self.device = SimDevice(9, simdata=[SimData(EPICK_REQUEST_ADDR, values=values, datatype=DataType.REGISTERS)],
                                action=self._action)
        self.loop = asyncio.new_event_loop()
        ready = threading.Event()

        async def start():
            self.server = ModbusTcpServer(self.device, framer=FramerType.RTU, address=("127.0.0.1", 0))
            await self.server.serve_forever(background=True)
            self.port = self.server.transport.sockets[0].getsockname()[1]
            ready.set()
        self.thread = threading.Thread(target=lambda: (self.loop.run_until_complete(start()), self.loop.run_forever()),
                                       daemon=True)
        self.thread.start()
        assert ready.wait(5)

    def status_registers(self) -> list:
        s = self.status
        b = [s["gACT"] | s["gMOD"] << 1 | s["gGTO"] << 3 | s["gSTA"] << 4 | s["gOBJ"] << 6, s["gVAS"],
             s["kFLT"] << 4 | s["gFLT"], s["gPR"], s["gPO"], 0]
        return [b[0] << 8 | b[1], b[2] << 8 | b[3], b[4] << 8 | b[5]]

    def _on_request(self, regs):
        b = [regs[0] >> 8, regs[0] & 0xFF, regs[1] >> 8, regs[1] & 0xFF, regs[2] >> 8, regs[2] & 0xFF]
        r = {"rACT": b[0] & 1, "rMOD": b[0] >> 1 & 3, "rGTO": b[0] >> 3 & 1, "rATR": b[0] >> 4 & 1,
             "rPR": b[3], "rSP": b[4], "rFR": b[5]}
        self.requests.append(r)
        s = self.status
        s.update(gACT=r["rACT"], gMOD=r["rMOD"], gGTO=r["rGTO"], gSTA=3 if r["rACT"] else 0, gPR=r["rPR"],
                 gPO=100, gOBJ=3, gVAS=0)
        if r["rACT"] and r["rATR"]:
            s.update(gVAS=3)                                     # active release: back to atmosphere
        elif r["rACT"] and r["rGTO"]:
            s.update(gVAS=1, gPO=r["rPR"], gOBJ=2) if self.object_present else s.update(gVAS=1, gPO=98, gOBJ=0)

    async def _action(self, fc, start, address, count, regs, values):
        from pymodbus.constants import ExcCodes
        if fc in (3, 4, 23):
            self.read_fcs.append(fc)
        if fc == 4:
            return ExcCodes.ILLEGAL_FUNCTION
        if fc == 16 and address == EPICK_REQUEST_ADDR and count == 3:
            self._on_request(list(values))
        elif fc == 3 and address == EPICK_STATUS_ADDR:
            off = EPICK_STATUS_ADDR - start
            regs[off:off + 3] = self.status_registers()
        elif fc == 3:
            return ExcCodes.ILLEGAL_ADDRESS
        return None

    def close(self):
        asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop).result(5)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


# --- fake pyrealsense2 -----------------------------------------------------------------------------------------------
class _FakeIntr:
    def __init__(self, w, h):
        self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = w, h, 0.667 * w, 0.667 * w, w / 2, h / 2


class _FakeFrame:
    def __init__(self, data, intr=None):
        self.data, self.intr = data, intr
        self.profile = self

    def get_data(self):
        return self.data

    def as_video_stream_profile(self):
        return self

    def get_intrinsics(self):
        return self.intr


class _FakeFrameset:
    def __init__(self, depth, color):
        self.depth, self.color = depth, color

    def get_depth_frame(self):
        return self.depth

    def get_color_frame(self):
        return self.color


class FakeRealSense:
    """The parts of pyrealsense2 hardware.RealSenseCameras uses: context/devices, config, pipeline, align and the
    three filters.
    Each camera sees a flat plane 0.1 m in front of it (depth unit 0.1 mm), with one 'near' pixel at 0.05 m."""
    class camera_info:
        serial_number = "serial_number"

    class stream:
        depth, color = "depth", "color"

    class format:
        z16, bgr8 = "z16", "bgr8"

    def __init__(self, serials=("111", "222")):
        self.serials = list(serials)
        self.started = []

    def context(self):
        fake = self

        class _Dev:
            def __init__(self, s):
                self.s = s

            def get_info(self, key):
                return self.s

        class _Ctx:
            def query_devices(self):
                return [_Dev(s) for s in fake.serials]
        return _Ctx()

    def config(self):
        class _Conf:
            def enable_device(self, s):
                self.serial = s

            def enable_stream(self, *a):
                pass
        return _Conf()

    def pipeline(self):
        fake = self

        class _Pipe:
            def start(self, conf):
                fake.started.append(conf.serial)
                self.serial = conf.serial
                return self

            def get_device(self):
                return self

            def first_depth_sensor(self):
                return self

            def get_depth_scale(self):
                return 1e-4

            def wait_for_frames(self, timeout_ms=5000):
                time.sleep(0.01)
                d = np.full((480, 640), 1000, np.uint16)
                d[240, 300] = 500
                d[0:10, 200:210] = 0
                c = np.zeros((480, 640, 3), np.uint8)
                c[..., 0] = 255                                     # blue in BGR
                return _FakeFrameset(_FakeFrame(d, _FakeIntr(640, 480)), _FakeFrame(c))

            def stop(self):
                pass
        return _Pipe()

    def align(self, to):
        class _Align:
            def process(self, fs):
                return fs
        return _Align()

    def decimation_filter(self, m):
        class _Dec:
            def process(self, f):
                return _FakeFrame(f.data[::2, ::2], _FakeIntr(f.intr.width // 2, f.intr.height // 2))
        return _Dec()

    def threshold_filter(self, lo, hi):
        class _Thr:
            def process(self, f):
                d = f.data.astype(np.float64) * 1e-4
                return _FakeFrame(np.where((d >= lo) & (d <= hi), f.data, 0).astype(np.uint16), f.intr)
        return _Thr()

    def temporal_filter(self, *a):
        class _Tmp:
            def process(self, f):
                return f
        return _Tmp()
