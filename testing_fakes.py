"""testing_fakes.py — the hardware fakes test_all.py's real-robot tests drive the backend with.

Library-level stand-ins, so that hardware.py and real_robot.py run unchanged against them: ur_rtde's
RTDEReceiveInterface / RTDEControlInterface (`FakeRTDEReceive`, `FakeRTDEControl`), a gripper driver
(`FakeGripper`), a local socket server speaking the Robotiq URCap ASCII protocol (`FakeUrcapServer`), a pymodbus
server holding the EPick registers (`FakeEpickModbus`) and the parts of pyrealsense2 the cameras use
(`FakeRealSense`). No hardware and no network beyond 127.0.0.1.

The ur_rtde and pyrealsense2 fakes are strict (`StrictAPI`): they offer only the methods and argument signatures
the real libraries have, from tables read out of the real wheels' bindings (UR_RTDE_CONTROL_API,
UR_RTDE_RECEIVE_API, RS_*_API), so a misspelled method or a wrong argument order fails a test as it would on the arm.
"""
import asyncio
import functools
import inspect
import numbers
import re
import socket
import threading
import time

import numpy as np

# --- the real libraries' APIs: what the strict fakes accept -------------------------------------------------------
# Taken from the ur_rtde 1.6.5 wheel (ur_rtde-1.6.5-cp311-cp311-manylinux_2_17_x86_64, PyPI): the pybind11 docstrings
# of rtde_control.RTDEControlInterface and rtde_receive.RTDEReceiveInterface (`Class.method.__doc__`, first
# signature line; moveL/moveJ: the pose / q overload, not the path one). Each entry: method -> its parameters in
# order, "name:T" with T = L list, f float, i int, b bool, s str, * any; "?" = has a default; pybind11's unnamed
# "argN" parameters are positional-only (the real library rejects them as keywords too).
UR_RTDE_CONTROL_API = dict.fromkeys("""
    disconnect endFreedriveMode endTeachMode forceModeStop getActualToolFlangePose getAsyncOperationProgress
    getAsyncOperationProgressEx getFreedriveStatus getJointTorques getRobotStatus getStepTime getTCPOffset
    getTargetJointAccelerations getTargetWaypoint initPeriod isConnected isProgramRunning isSteady jogStop
    kickWatchdog readContactDetection reconnect reuploadScript stopContactDetection stopScript teachMode
    triggerProtectiveStop zeroFtSensor""".split(), "")   # the methods without parameters
UR_RTDE_CONTROL_API.update({
    'directTorque': 'torque:L viscous_scale:L? coulomb_scale:L?',
    'enableExternalFtSensor': 'enable:b sensor_mass:f? sensor_measuring_offset:L? sensor_cog:L?',
    'forceMode': 'arg0:L arg1:L arg2:L arg3:i arg4:L', 'forceModeSetDamping': 'arg0:f',
    'forceModeSetGainScaling': 'arg0:f', 'freedriveMode': 'free_axes:L? feature:L?',
    'ftRtdeInputEnable': 'enable:b sensor_mass:f? sensor_measuring_offset:L? sensor_cog:L?',
    'getActualJointPositionsHistory': 'arg0:i', 'getCoriolisAndCentrifugalTorques': 'q:L? qd:L?',
    'getForwardKinematics': 'q:L? tcp_offset:L?',
    'getInverseKinematics': 'x:L qnear:L? max_position_error:f? max_orientation_error:f?',
    'getInverseKinematicsHasSolution': 'x:L qnear:L? max_position_error:f? max_orientation_error:f?',
    'getJacobian': 'pos:L? tcp:L?', 'getJacobianTimeDerivative': 'pos:L? vel:L? tcp:L?',
    'getMassMatrix': 'q:L? include_rotors_inertia:b?', 'isJointsWithinSafetyLimits': 'arg0:L',
    'isPoseWithinSafetyLimits': 'arg0:L', 'jogStart': 'speeds:L feature:i? acc:f? custom_frame:L?',
    'moveJ': 'q:L speed:f? acceleration:f? asynchronous:b?',
    'moveJ_IK': 'pose:L speed:f? acceleration:f? asynchronous:b?',
    'moveL': 'pose:L speed:f? acceleration:f? asynchronous:b?',
    'moveL_FK': 'q:L speed:f? acceleration:f? asynchronous:b?', 'movePath': 'path:* asynchronous:b?',
    'moveUntilContact': 'xd:L direction:L? acceleration:f?', 'poseTrans': 'p_from:L p_from_to:L',
    'sendCustomScript': 'arg0:s', 'sendCustomScriptFile': 'arg0:s', 'sendCustomScriptFunction': 'arg0:s arg1:s',
    'servoC': 'pose:L speed:f? acceleration:f? blend:f?', 'servoJ': 'arg0:L arg1:f arg2:f arg3:f arg4:f arg5:f',
    'servoL': 'arg0:L arg1:f arg2:f arg3:f arg4:f arg5:f', 'servoStop': 'a:f?', 'setCustomScriptFile': 'arg0:s',
    'setExternalForceTorque': 'arg0:L', 'setGravity': 'arg0:L', 'setPayload': 'arg0:f arg1:L',
    'setTargetPayload': 'mass:f cog:L? inertia:L?', 'setTcp': 'arg0:L', 'setWatchdog': 'min_frequency:f?',
    'speedJ': 'qd:L acceleration:f? time:f?', 'speedL': 'xd:L acceleration:f? time:f?', 'speedStop': 'a:f?',
    'startContactDetection': 'direction:L?', 'stopJ': 'a:f? asynchronous:b?', 'stopL': 'a:f? asynchronous:b?',
    'toolContact': 'arg0:L', 'waitPeriod': 'arg0:*',
})
UR_RTDE_RECEIVE_API = dict.fromkeys("""
    disconnect getActualCurrent getActualDigitalInputBits getActualDigitalOutputBits getActualExecutionTime
    getActualJointVoltage getActualMainVoltage getActualMomentum getActualQ getActualQd getActualRobotCurrent
    getActualRobotVoltage getActualTCPForce getActualTCPPose getActualTCPSpeed getActualToolAccelerometer
    getFtRawWrench getJointControlOutput getJointMode getJointTemperatures getPayload getPayloadCog
    getPayloadInertia getRobotMode getRobotStatus getRuntimeState getSafetyMode getSafetyStatusBits getSpeedScaling
    getSpeedScalingCombined getStandardAnalogInput0 getStandardAnalogInput1 getStandardAnalogOutput0
    getStandardAnalogOutput1 getTargetCurrent getTargetMoment getTargetQ getTargetQd getTargetQdd
    getTargetSpeedFraction getTargetTCPPose getTargetTCPSpeed getTimestamp initPeriod isConnected isEmergencyStopped
    isProtectiveStopped reconnect stopFileRecording""".split(), "")   # the methods without parameters
UR_RTDE_RECEIVE_API.update({
    'getDigitalInState': 'arg0:i', 'getDigitalOutState': 'arg0:i', 'getOutputDoubleRegister': 'arg0:i',
    'getOutputIntRegister': 'arg0:i', 'startFileRecording': 'filename:s variables:L?', 'waitPeriod': 'arg0:*',
})


@functools.lru_cache(maxsize=None)
def _parse_spec(spec: str) -> inspect.Signature:
    params = []
    for word in spec.split():
        name, _, code = word.partition(":")
        opt = code.endswith("?")
        kind = (inspect.Parameter.POSITIONAL_ONLY if re.fullmatch(r"arg\d+", name)
                else inspect.Parameter.POSITIONAL_OR_KEYWORD)
        params.append(inspect.Parameter(name.replace("-", "_"), kind,
                                        default=None if opt else inspect.Parameter.empty,
                                        annotation=code.rstrip("?")))
    return inspect.Signature(params)


def _type_ok(code: str, v) -> bool:
    """pybind11's conversions, roughly: a list parameter takes any non-string sequence, float takes any real number,
    int only integers (not a float), str only str; bool and enum-like parameters take anything."""
    if code == "L":
        return isinstance(v, (list, tuple, np.ndarray)) and not isinstance(v, str)
    if code == "f":
        return isinstance(v, numbers.Real) and not isinstance(v, (list, tuple, np.ndarray))
    if code == "i":
        return isinstance(v, numbers.Integral)
    if code == "s":
        return isinstance(v, str)
    return True


def _checked(fn, where: str, name: str, specs):
    """fn, called only with arguments that bind to one of the real signatures `specs`, else TypeError."""
    sigs = [_parse_spec(s) for s in ((specs,) if isinstance(specs, str) else specs)]

    def call(*args, **kwargs):
        reasons = []
        for sig in sigs:
            try:
                bound = sig.bind(*args, **kwargs)
            except TypeError as e:
                reasons.append(str(e))
                continue
            bad = [f"{k}={v!r}" for k, v in bound.arguments.items() if not _type_ok(sig.parameters[k].annotation, v)]
            if bad:
                reasons.append("wrong type " + ", ".join(bad))
                continue
            return fn(*args, **kwargs)
        raise TypeError(f"{where}.{name}(): incompatible function arguments ({'; '.join(reasons)}); the real "
                        f"signature is {name}{' or '.join(str(s) for s in sigs)}")
    return call


class StrictAPI:
    """A fake that offers only the real library's API: an attribute not in `_API` raises AttributeError, a call whose
    arguments do not bind to the real signature (names, order, count, rough types) raises TypeError, as pybind11
    does. The fake's own state (instance attributes, which tests read and set) and its test helpers (`_HELPERS`)
    stay reachable; an API method the fake does not implement goes to `_default(name)`. `_API` values: a spec
    string (or a tuple of them: overloads), or None for a plain attribute / property."""
    _API: dict = {}
    _WHERE = "library"
    _HELPERS: frozenset = frozenset()

    def __getattribute__(self, name):
        if name.startswith("_") or name in object.__getattribute__(self, "__dict__"):
            return object.__getattribute__(self, name)
        cls = type(self)
        if name in cls._HELPERS:
            return object.__getattribute__(self, name)
        if name not in cls._API:
            raise AttributeError(f"{cls._WHERE} object has no attribute {name!r} (strict fake {cls.__name__}: "
                                 f"only the real library's API)")
        spec = cls._API[name]
        try:
            attr = object.__getattribute__(self, name)
        except AttributeError:
            attr = object.__getattribute__(self, "_default")(name)
        return attr if spec is None else _checked(attr, cls._WHERE, name, spec)

    def _default(self, name):
        raise AttributeError(f"{type(self).__name__} does not fake {name!r}")


# --- ur_rtde and a gripper driver ------------------------------------------------------------------------------------
FAKE_TCP_OFFSET = [0.0, 0.0, 0.175, 0.0, 0.0, 0.0]   # the fake pendant's TCP (flange -> cup lip): what the tests'
#                                                      configs state; docs/REAL_ROBOT.md's example states it too
FAKE_PAYLOAD = (1.1, [0.0, 0.0, 0.07])                 # kg, m: the fake pendant's payload before setPayload


class FakeRTDEReceive(StrictAPI):
    """rtde_receive.RTDEReceiveInterface (ur_rtde 1.6.5's API only); the pose is the fake robot's state."""
    _API, _WHERE, _HELPERS = UR_RTDE_RECEIVE_API, "rtde_receive.RTDEReceiveInterface", frozenset({"stopped"})

    def __init__(self, pose=(0.1, -0.4, 0.05, 3.1, 0.1, 0.0), speed=(0.0,) * 6, force=(0.0,) * 6):
        self.pose, self.speed, self.force = list(pose), list(speed), list(force)
        self.connected, self.fail_after, self.calls = True, None, 0
        self.reconnects = 0
        self.q = [0.0, -1.5, 1.5, -1.5, -1.5, 0.0]                 # joint positions, rad (elbow 1.5: not stretched)
        self.safety_mode = 1                                         # UR safety mode: 1 normal, 3 protective stop, ...
        self.safety_reads = 0
        self.payload, self.payload_cog = FAKE_PAYLOAD[0], list(FAKE_PAYLOAD[1])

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

    def getPayload(self):
        return float(self.payload)

    def getPayloadCog(self):
        return list(self.payload_cog)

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


class FakeRTDEControl(StrictAPI):
    """rtde_control.RTDEControlInterface (ur_rtde 1.6.5's API only); records every call; moves the fake receive pose.
    The asynchronous moveL / moveJ run for `async_polls` reads of getAsyncOperationProgress (0 while running, then
    -1 / -2 alternating per finished operation, as ur_rtde reports) with the arm moving (speed non-zero) until they
    end or stopL / stopJ stops them."""
    _API, _WHERE, _HELPERS = UR_RTDE_CONTROL_API, "rtde_control.RTDEControlInterface", frozenset({"names"})

    def __init__(self, recv, tcp_offset=FAKE_TCP_OFFSET, async_polls=3):
        self.recv, self.calls, self.force_mode_results = recv, [], []
        self.frozen = False                                         # True: speed commands do not move the fake arm
        self.watchdog_hz, self.last_kick, self.kicks, self.watchdog_tripped = None, 0.0, 0, False
        self._watch = threading.Event()
        self.tcp_offset, self.async_polls = list(tcp_offset), async_polls
        self.moving, self.progress, self._polls_left, self._done_value, self._goal = None, -1, 0, -1, None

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

    def getTCPOffset(self):
        return list(self.tcp_offset)

    def setPayload(self, mass, cog):
        self._rec("setPayload", mass, list(cog))
        self.recv.payload, self.recv.payload_cog = float(mass), list(cog)
        return True

    def forceMode(self, task_frame, selection, wrench, ftype, limits):
        self._rec("forceMode", list(task_frame), list(selection), list(wrench), ftype, list(limits))
        if self._dead():
            return False
        return self.force_mode_results.pop(0) if self.force_mode_results else True

    def speedL(self, xd, acceleration=0.25, time=0.0):
        self._rec("speedL", list(xd), acceleration)
        if self._dead():
            return False
        if not self.frozen:
            self.recv.pose[2] = max(self.recv.pose[2], 0.1)
        return True

    def speedJ(self, qd, acceleration=0.5, time=0.0):                 # 2 cm and 10 ms of joint motion per command
        self._rec("speedJ", list(qd), acceleration, list(self.recv.q))
        if self._dead():
            return False
        if not self.frozen:
            self.recv.q = list(np.asarray(self.recv.q) + 0.01 * np.asarray(qd))
            self.recv.pose[2] += 0.02
        return True

    def _start_move(self, kind, goal, asynchronous):
        if self._dead():
            return False
        if not asynchronous:                                        # blocking: done when it returns
            self._finish(kind, goal)
            return True
        self.moving, self._goal, self._polls_left, self.progress = kind, goal, self.async_polls, 0
        self.recv.speed = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]
        return True

    def _finish(self, kind, goal):
        if kind == "moveL":
            self.recv.pose = list(goal)
        else:
            self.recv.q = list(goal)
        self.moving, self.recv.speed = None, [0.0] * 6
        self._done_value = -2 if self._done_value == -1 else -1
        self.progress = self._done_value

    def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False):
        self._rec("moveL", list(pose), speed, acceleration, asynchronous)
        return self._start_move("moveL", pose, asynchronous)

    def moveJ(self, q, speed=1.05, acceleration=1.4, asynchronous=False):
        self._rec("moveJ", list(q), speed, acceleration, asynchronous)
        return self._start_move("moveJ", q, asynchronous)

    def getAsyncOperationProgress(self):
        if self.moving is not None and not self._dead():
            self._polls_left -= 1
            if self._polls_left <= 0:
                self._finish(self.moving, self._goal)
        return self.progress

    def _stop_move(self, name, a):
        self._rec(name, a)
        if self.moving is not None:                                 # decelerates and ends the operation early
            self.moving, self.recv.speed = None, [0.0] * 6
            self._done_value = -2 if self._done_value == -1 else -1
            self.progress = self._done_value

    def stopL(self, a=10.0, asynchronous=False):
        self._stop_move("stopL", a)

    def stopJ(self, a=2.0, asynchronous=False):
        self._stop_move("stopJ", a)

    def _default(self, name):          # forceModeStop, speedStop, zeroFtSensor, forceModeSetDamping, stopScript, ...
        return lambda *a, **k: (self._rec(name, *a, *k.values()), True)[1]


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
# The parts of pyrealsense2's API the fakes offer, from the pyrealsense2 2.55.1.6486 wheel (cp311 manylinux1, PyPI):
# its pybind11 docstrings, in the notation of the ur_rtde table above ("e" = an rs enum value). Overloads are tuples.
RS_MODULE_API = {                       # module-level constructors and enums
    "context": ("", "json_settings:*"), "config": "", "pipeline": ("", "ctx:*"), "align": "align_to:e",
    "decimation_filter": ("", "magnitude:f"), "threshold_filter": "min_dist:f? max_dist:f?",
    "temporal_filter": ("", "smooth_alpha:f smooth_delta:f persistence_control:i"),
    "stream": None, "format": None, "camera_info": None, "option": None, "timestamp_domain": None,
}
RS_CONTEXT_API = {"query_devices": ("", "arg0:i"), "devices": None}
RS_DEVICE_API = {"get_info": "info:e", "supports": "info:e", "first_depth_sensor": "", "query_sensors": "",
                 "sensors": None}
RS_SENSOR_API = {"get_stream_profiles": "", "profiles": None, "get_depth_scale": "", "get_info": "info:e",
                 "supports": ("arg0:e",), "set_option": "option:e value:f", "get_option": "option:e",
                 "get_supported_options": "", "is_depth_sensor": ""}
RS_STREAM_PROFILE_API = {"stream_type": "", "format": "", "fps": "", "stream_index": "", "is_video_stream_profile": "",
                         "as_video_stream_profile": "", "width": "", "height": "", "get_intrinsics": "",
                         "intrinsics": None, "get_extrinsics_to": "to:*"}
RS_CONFIG_API = {"enable_device": "serial:s", "disable_all_streams": "",
                 "enable_stream": ("stream_type:e stream_index:i width:i height:i format:e framerate:i",
                                   "stream_type:e", "stream_type:e stream_index:i",
                                   "stream_type:e format:e framerate:i",
                                   "stream_type:e width:i height:i format:e framerate:i",
                                   "stream_type:e stream_index:i format:e framerate:i")}
RS_PIPELINE_API = {"start": ("", "config:*", "callback:*", "config:* callback:*"), "stop": "",
                   "wait_for_frames": "timeout_ms:i?", "try_wait_for_frames": "timeout_ms:i?", "poll_for_frames": "",
                   "get_active_profile": ""}
RS_PIPELINE_PROFILE_API = {"get_device": "", "get_stream": "stream_type:e stream_index:i?", "get_streams": ""}
RS_FRAME_API = {"get_data": "", "data": None, "get_profile": "", "profile": None, "get_timestamp": "",
                "timestamp": None, "get_frame_timestamp_domain": "", "get_frame_number": "", "get_width": "",
                "get_height": "", "get_depth_frame": "", "get_color_frame": "", "size": ""}
RS_BLOCK_API = {"process": ("frames:*", "frame:*"), "set_option": "option:e value:f", "get_option": "option:e"}

# what a D405 lists (Intel's D405 datasheet modes, abridged): depth z16 and colour bgr8/rgb8, (w, h) at these fps
D405_MODES = {(1280, 720): (5, 15, 30), (848, 480): (5, 15, 30, 60, 90), (640, 480): (5, 15, 30, 60, 90),
              (640, 360): (5, 15, 30, 60, 90), (480, 270): (5, 15, 30, 60, 90), (424, 240): (5, 15, 30, 60, 90)}
D405_PROFILES = [(s, f, w, h, fps) for (w, h), rates in D405_MODES.items() for fps in rates
                 for s, f in (("depth", "z16"), ("color", "bgr8"), ("color", "rgb8"))]


class _FakeIntr:
    def __init__(self, w, h):
        self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = w, h, 0.667 * w, 0.667 * w, w / 2, h / 2
        self.coeffs, self.model = [0.0] * 5, "brown_conrady"


class _FakeProfile(StrictAPI):
    _API, _WHERE = RS_STREAM_PROFILE_API, "pyrealsense2.stream_profile"

    def __init__(self, stream, fmt, w, h, fps):
        self._s, self._f, self._w, self._h, self._fps = stream, fmt, w, h, fps

    def stream_type(self):
        return self._s

    def format(self):
        return self._f

    def fps(self):
        return self._fps

    def stream_index(self):
        return 0

    def is_video_stream_profile(self):
        return True

    def as_video_stream_profile(self):
        return self

    def width(self):
        return self._w

    def height(self):
        return self._h

    def get_intrinsics(self):
        return _FakeIntr(self._w, self._h)

    def get_extrinsics_to(self, to):
        class _Extr:                                     # D405: colour from the left imager, the depth origin
            rotation, translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        return _Extr()


class _FakeFrame(StrictAPI):
    _API, _WHERE = RS_FRAME_API, "pyrealsense2.frame"

    def __init__(self, data, intr=None, stream="depth", ts_ms=None, domain="global_time"):
        self.data, self.intr = data, intr
        self._ts, self._domain, self._stream = time.time() * 1e3 if ts_ms is None else ts_ms, domain, stream

    @property
    def profile(self):
        h, w = self.data.shape[:2]
        p = _FakeProfile(self._stream, "z16" if self._stream == "depth" else "bgr8", w, h, 15)
        intr = self.intr
        p.__dict__["get_intrinsics"] = lambda: intr
        return p

    def get_profile(self):
        return self.profile

    def get_data(self):
        return self.data

    def get_timestamp(self):
        return self._ts

    def get_frame_timestamp_domain(self):
        return self._domain

    def get_width(self):
        return self.data.shape[1]

    def get_height(self):
        return self.data.shape[0]


class _FakeFrameset(_FakeFrame):
    def __init__(self, depth, color, ts_ms, domain):
        super().__init__(depth.data, depth.intr, "depth", ts_ms, domain)
        self.depth, self.color = depth, color

    def get_depth_frame(self):
        return self.depth

    def get_color_frame(self):
        return self.color

    def size(self):
        return 2 if self.color is not None else 1


class FakeRealSense(StrictAPI):
    """pyrealsense2, the parts hardware.RealSenseCameras uses, strict like the ur_rtde fakes (RS_*_API): context and
    devices, each device's depth sensor with its stream profiles (`profiles`: (stream, format, w, h, fps) tuples,
    default a D405's) and options, config, pipeline (start refuses a mode the sensor does not list, as librealsense
    does: "Couldn't resolve requests"), align and the three filters. Each camera sees a flat plane 0.1 m in front of it
    (depth unit 0.1 mm) with one 'near' pixel at 0.05 m; frames carry global-time timestamps, `frame_age_s` old (a
    test makes them stale) and then show the plane at `stale_depth` (0.2 m) so a stale frame is recognisable."""
    _API, _WHERE = RS_MODULE_API, "pyrealsense2"

    class camera_info:
        serial_number, name = "serial_number", "name"

    class stream:
        depth, color = "depth", "color"

    class format:
        z16, bgr8, rgb8 = "z16", "bgr8", "rgb8"

    class option:
        enable_auto_exposure, exposure = "enable_auto_exposure", "exposure"

    class timestamp_domain:
        hardware_clock, system_time, global_time = "hardware_clock", "system_time", "global_time"

    def __init__(self, serials=("111", "222"), profiles=D405_PROFILES):
        self.serials = list(serials)
        self.started = []
        self.profiles = list(profiles)
        self.options = {}                                           # serial -> {option: value} set on its sensor
        self.frame_age_s, self.stale_depth = 0.0, 2000
        self.color_fn = None                                        # serial -> (480, 640, 3) BGR image, else blue

    def context(self, json_settings=None):
        fake = self

        class _Sensor(StrictAPI):
            _API, _WHERE = RS_SENSOR_API, "pyrealsense2.depth_sensor"

            def __init__(self, s):
                self._serial = s

            def get_stream_profiles(self):
                return [_FakeProfile(*p) for p in fake.profiles]

            def get_depth_scale(self):
                return 1e-4

            def supports(self, opt):
                return opt in ("enable_auto_exposure", "exposure")

            def set_option(self, opt, value):
                fake.options.setdefault(self._serial, {})[opt] = value

            def get_option(self, opt):
                return fake.options.get(self._serial, {}).get(opt, 0.0)

            def is_depth_sensor(self):
                return True

        class _Dev(StrictAPI):
            _API, _WHERE = RS_DEVICE_API, "pyrealsense2.device"

            def __init__(self, s):
                self._serial = s

            def get_info(self, info):
                return self._serial if info == "serial_number" else "Intel RealSense D405"

            def first_depth_sensor(self):
                return _Sensor(self._serial)

            def query_sensors(self):
                return [_Sensor(self._serial)]

        class _Ctx(StrictAPI):
            _API, _WHERE = RS_CONTEXT_API, "pyrealsense2.context"

            def query_devices(self, product_line=None):
                return [_Dev(s) for s in fake.serials]
        fake._dev_class = _Dev
        return _Ctx()

    def config(self):
        class _Conf(StrictAPI):
            _API, _WHERE = RS_CONFIG_API, "pyrealsense2.config"

            def __init__(self):
                self.serial, self.streams = None, []

            def enable_device(self, serial):
                self.serial = serial

            def enable_stream(self, *a):
                if len(a) == 5:                                     # (stream, w, h, format, fps), the form we use
                    self.streams.append((a[0], a[3], a[1], a[2], a[4]))

            def disable_all_streams(self):
                self.streams = []
        return _Conf()

    def pipeline(self, ctx=None):
        fake = self

        class _Pipe(StrictAPI):
            _API, _WHERE = RS_PIPELINE_API, "pyrealsense2.pipeline"

            def start(self, config=None):
                for req in config.streams:
                    if req not in fake.profiles:
                        raise RuntimeError("Couldn't resolve requests")
                fake.started.append(config.serial)
                self._serial = config.serial
                return self._profile()

            def _profile(self):
                serial = self._serial

                class _PP(StrictAPI):
                    _API, _WHERE = RS_PIPELINE_PROFILE_API, "pyrealsense2.pipeline_profile"

                    def get_device(self):
                        fake.context()
                        return fake._dev_class(serial)

                    def get_stream(self, stream_type, stream_index=-1):
                        return _FakeProfile(stream_type, "z16" if stream_type == "depth" else "bgr8", 640, 480, 15)
                return _PP()

            def get_active_profile(self):
                return self._profile()

            def wait_for_frames(self, timeout_ms=5000):
                time.sleep(0.01)
                ts = (time.time() - fake.frame_age_s) * 1e3             # captured now (before the image is made)
                stale = fake.frame_age_s > 0
                d = np.full((480, 640), fake.stale_depth if stale else 1000, np.uint16)
                d[240, 300] = 500
                d[0:10, 200:210] = 0
                if fake.color_fn is not None:
                    c = np.ascontiguousarray(fake.color_fn(self._serial), np.uint8)
                else:
                    c = np.zeros((480, 640, 3), np.uint8)
                    c[..., 0] = 255                                 # blue in BGR
                return _FakeFrameset(_FakeFrame(d, _FakeIntr(640, 480), "depth", ts),
                                     _FakeFrame(c, _FakeIntr(640, 480), "color", ts), ts, "global_time")

            def stop(self):
                pass
        return _Pipe()

    def align(self, align_to):
        class _Align(StrictAPI):
            _API, _WHERE = RS_BLOCK_API, "pyrealsense2.align"

            def process(self, fs):
                return fs
        return _Align()

    def decimation_filter(self, magnitude=2.0):
        class _Dec(StrictAPI):
            _API, _WHERE = RS_BLOCK_API, "pyrealsense2.decimation_filter"

            def process(self, f):
                return _FakeFrame(f.data[::2, ::2], _FakeIntr(f.intr.width // 2, f.intr.height // 2), "depth",
                                  f.get_timestamp())
        return _Dec()

    def threshold_filter(self, min_dist=0.15, max_dist=4.0):
        lo, hi = min_dist, max_dist

        class _Thr(StrictAPI):
            _API, _WHERE = RS_BLOCK_API, "pyrealsense2.threshold_filter"

            def process(self, f):
                d = f.data.astype(np.float64) * 1e-4
                return _FakeFrame(np.where((d >= lo) & (d <= hi), f.data, 0).astype(np.uint16), f.intr, "depth",
                                  f.get_timestamp())
        return _Thr()

    def temporal_filter(self, *a):
        class _Tmp(StrictAPI):
            _API, _WHERE = RS_BLOCK_API, "pyrealsense2.temporal_filter"

            def process(self, f):
                return f
        return _Tmp()
