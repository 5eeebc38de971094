"""Helpers for the ROS integration tests: the real `csm_node` in a subprocess, and an in-process
rclpy client node that listens, calls services and sets parameters. No mocks.

Every wait is bounded; every process started here is stopped by its PID.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

REPO = Path(__file__).resolve().parents[2]


def node_command(*ros_args: str) -> list[str]:
    """Command line of the node executable (`csm_node`'s entry point, run from this checkout)."""
    return [sys.executable, "-m", "csm_ros.ros.node", "--ros-args", *ros_args]


class NodeProcess:
    """`csm_node` (or another command) in a subprocess; output collected in the background."""

    def __init__(self, command: list[str], *, env: dict | None = None):
        full_env = dict(os.environ)
        full_env.update(env or {})
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        full_env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
        self.command = command
        self.proc = subprocess.Popen(command, cwd=REPO, env=full_env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.pid = self.proc.pid
        self._lines: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._lock:
                self._lines.append(line)

    def output(self) -> str:
        with self._lock:
            return "".join(self._lines)

    def wait_output(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.05)
        return False

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Send `sig`, wait up to `timeout`, then SIGKILL. Returns the exit status."""
        if self.proc.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(10)
                self._reader.join(2)
                raise AssertionError(f"process {self.pid} ignored signal {sig}; killed.\n{self.output()}")
        self._reader.join(5)
        return self.proc.returncode

    def kill(self) -> None:
        """Last resort (fixture finalisers): SIGKILL the process if it is still running."""
        if self.proc.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
            self.proc.wait(10)


def running_node(*ros_args: str):
    """Generator for a module fixture: the real node with `ros_args`, up (its first status
    line printed); stopped with SIGTERM afterwards, which must exit 0 and leave no process."""
    proc = NodeProcess(node_command(*ros_args))
    try:
        assert proc.wait_output("particles", 120), proc.output()
        yield proc
    finally:
        try:
            rc = proc.stop(signal.SIGTERM)
        finally:
            proc.kill()
        assert rc == 0, f"csm_node exited with {rc} on SIGTERM:\n{proc.output()[-3000:]}"
        assert not process_alive(proc.pid)


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE)


class Listener:
    """Collects messages of one topic (thread-safe); `wait` blocks until a predicate holds."""

    def __init__(self, node, msg_type, topic: str, qos=RELIABLE):
        self.messages: list = []
        self._cond = threading.Condition()
        self.sub = node.create_subscription(msg_type, topic, self._on, qos)

    def _on(self, msg) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def clear(self) -> None:
        with self._cond:
            self.messages.clear()

    def wait(self, pred: Callable[[list], bool] = lambda m: len(m) > 0, timeout: float = 20.0):
        """Wait until `pred(messages)` is true; returns the messages (raises on timeout)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred(self.messages):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"condition not met on {self.sub.topic_name} "
                                       f"({len(self.messages)} messages)")
                self._cond.wait(min(left, 0.1))
            return list(self.messages)

    def latest(self, timeout: float = 20.0):
        return self.wait(timeout=timeout)[-1]


def wait_future(future, timeout: float):
    done = threading.Event()
    future.add_done_callback(lambda f: done.set())
    if not done.wait(timeout):
        raise TimeoutError("no response")
    return future.result()


class Client:
    """An in-process rclpy node spun by a background executor."""

    def __init__(self, name: str = "csm_test_client"):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        self._clients = {}

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - context shut down
            pass

    def listen(self, msg_type, topic: str, qos=RELIABLE) -> Listener:
        return Listener(self.node, msg_type, topic, qos)

    def publisher(self, msg_type, topic: str, qos=RELIABLE, *, wait_subscribers: float = 10.0):
        pub = self.node.create_publisher(msg_type, topic, qos)
        deadline = time.monotonic() + wait_subscribers
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        return pub

    def call(self, srv_type, name: str, request=None, timeout: float = 30.0):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        cli = self._clients[key]
        if not cli.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f"service {name} not available")
        return wait_future(cli.call_async(request if request is not None else srv_type.Request()), timeout)

    def parameters(self, node_name: str) -> AsyncParameterClient:
        key = ("params", node_name)
        if key not in self._clients:
            self._clients[key] = AsyncParameterClient(self.node, node_name)
        return self._clients[key]

    def set_parameters(self, node_name: str, params: dict, timeout: float = 30.0):
        """Set parameters through rclpy's parameter client; returns the SetParametersResult list."""
        pc = self.parameters(node_name)
        if not pc.wait_for_services(timeout_sec=timeout):
            raise TimeoutError(f"parameter services of {node_name} not available")
        plist = [Parameter(k, value=v) for k, v in params.items()]
        return wait_future(pc.set_parameters(plist), timeout).results

    def get_parameters(self, node_name: str, names: list[str], timeout: float = 30.0) -> dict:
        pc = self.parameters(node_name)
        if not pc.wait_for_services(timeout_sec=timeout):
            raise TimeoutError(f"parameter services of {node_name} not available")
        values = wait_future(pc.get_parameters(names), timeout).values
        return {n: Parameter.from_parameter_msg(_named(n, v)).value for n, v in zip(names, values)}

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(5)


def _named(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    return ParameterMsg(name=name, value=value)


def set_message_fields(msg, values: dict):
    """Fill a ROS message from a nested dict the way `ros2 topic pub` reads its YAML argument
    (unknown fields are an error)."""
    fields = msg.get_fields_and_field_types()
    for key, value in values.items():
        if key not in fields:
            raise ValueError(f"{type(msg).__name__} has no field '{key}'")
        current = getattr(msg, key)
        if isinstance(value, dict):
            set_message_fields(current, value)
        elif hasattr(current, "get_fields_and_field_types"):
            raise ValueError(f"field '{key}' needs a mapping, got {value!r}")
        elif isinstance(current, float) and not isinstance(value, bool):
            setattr(msg, key, float(value))  # YAML "1" for a float64 field, as ros2 topic pub accepts
        else:
            setattr(msg, key, value)
    return msg
