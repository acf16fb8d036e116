"""mosquitto (Debian ``mosquitto``): an MQTT message broker, one event-loop thread.

Its log goes to stdout (every packet at ``log_type all``), through a pipe
that this module relays into ``mosquitto.log``, the file the agent follows,
as a log shipper would. The deadlock is that shipper getting stuck: the
broker's next log write blocks on the full pipe and the whole broker stops,
its clients still connected and sending.
"""

from __future__ import annotations

import fcntl
import random
import signal
import subprocess
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt

from qbfd.sim.workloads.base import CLIENT_TIMEOUT, Client, Program, Server, WorkloadError, ensure_debian
from qbfd.sim.workloads.base import loopback_port, wait_until, write_pidfile

_F_SETPIPE_SZ = 1031  # Linux fcntl: the pipe's capacity (one page is the minimum)
LEAK_RATE = 2.0  # abandoned persistent sessions per second
RETAINED = 20_000  # messages of the bulk job


def _mqtt(client_id: str = "", clean_session: bool = True) -> mqtt.Client:
    return mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=clean_session,
                       protocol=mqtt.MQTTv311)


class MqttClient(Client):
    def __init__(self, port: int):
        self.c = _mqtt()
        self.c.connect("127.0.0.1", port, keepalive=30)
        self.c.loop_start()

    def _publish(self, topic: str, payload: bytes, qos: int, retain: bool = False) -> None:
        info = self.c.publish(topic, payload, qos=qos, retain=retain)
        if qos:
            info.wait_for_publish(CLIENT_TIMEOUT)
            if not info.is_published():
                raise TimeoutError(f"no PUBACK for {topic} within {CLIENT_TIMEOUT:g} s")

    def request(self, rng: random.Random) -> None:
        self._publish(f"sensors/{rng.randrange(50)}/temperature", rng.randbytes(rng.randint(20, 200)), qos=1)

    def burst(self, rng: random.Random, n: int) -> None:
        for _ in range(n):
            self.c.publish(f"sensors/{rng.randrange(50)}/samples", rng.randbytes(64), qos=0)
        self._publish("sensors/burst/end", b"", qos=1)

    def other_mode(self, rng: random.Random) -> None:
        # a telemetry mode: larger retained status messages instead of small readings
        self._publish(f"telemetry/{rng.randrange(200)}/status", rng.randbytes(2048), qos=1, retain=True)

    def close(self) -> None:
        self.c.disconnect()
        self.c.loop_stop()


class MosquittoBroker(Program):
    name = "mosquitto"
    kind = "MQTT message broker (Debian mosquitto 2, one event-loop thread), with a subscriber and publishers (paho-mqtt)"
    leak_rate = LEAK_RATE
    failures = ("deadlock", "crash", "resource_leak")
    how = {
        "deadlock": "the log shipper that reads the broker's stdout stops: its next log write blocks on the full pipe, the broker stops serving",
        "crash": "SIGKILL (as the OOM killer does); restarted",
        "resource_leak": "clients that open persistent sessions (clean session off, QoS 1 subscription) and vanish, two a second: the broker queues every message for them",
        "bulk_job": "20,000 retained messages published at once (a registry sync), then a new subscriber receives them all",
        "mode_change": "small QoS 1 readings replaced by 2 KiB retained status messages",
    }

    binary: str = "mosquitto"

    def __init__(self, run_dir: Path):
        super().__init__(run_dir)
        self.server: Server | None = None
        self._relay: threading.Thread | None = None
        self._relay_running = threading.Event()
        self._relay_running.set()
        self._subscriber: mqtt.Client | None = None
        self.received = 0
        self._leaked: list[str] = []

    @classmethod
    def setup(cls) -> None:
        cls.binary = ensure_debian("mosquitto", ("mosquitto", "/usr/sbin/mosquitto"))

    def log_path(self) -> Path:
        return self.run_dir / "mosquitto.log"

    def start(self) -> None:
        if not self.port:
            self.port = loopback_port()
        conf = self.run_dir / "mosquitto.conf"
        conf.write_text(
            f"listener {self.port} 127.0.0.1\n"
            "allow_anonymous true\n"
            "persistence false\n"
            "log_dest stdout\n"
            "log_type all\n"
            "log_timestamp true\n"
            "connection_messages true\n"
            # bounded, but far above what a run queues for its abandoned sessions
            "max_queued_messages 200000\n"
            "user root\n"
        )
        self.server = Server(self.name, [self.binary, "-c", str(conf)], self.run_dir / "mosquitto.start.log",
                             stdout=subprocess.PIPE)
        assert self.server.proc.stdout is not None
        # a small pipe: a stuck reader blocks the broker within a few log lines
        fcntl.fcntl(self.server.proc.stdout.fileno(), _F_SETPIPE_SZ, 4096)
        self._relay_running.set()
        self._relay = threading.Thread(target=self._relay_log, args=(self.server.proc.stdout,),
                                       name="mosquitto-log", daemon=True)
        self._relay.start()
        wait_until(self._ping, 20.0, f"mosquitto on 127.0.0.1:{self.port}", server=self.server)
        write_pidfile(self.pidfile, self.server.pid)
        if self._subscriber is None:
            self._subscriber = _mqtt("workload-consumer")
            self._subscriber.on_message = self._on_message
            self._subscriber.on_connect = lambda c, *a: c.subscribe([("sensors/#", 1), ("telemetry/#", 1)])
            self._subscriber.reconnect_delay_set(1, 2)
            self._subscriber.connect("127.0.0.1", self.port, keepalive=30)
            self._subscriber.loop_start()

    def _on_message(self, client, userdata, message) -> None:
        self.received += 1

    def _relay_log(self, pipe) -> None:
        with open(self.log_path(), "ab") as out:
            for line in pipe:
                out.write(line)
                out.flush()
                self._relay_running.wait()  # a stuck shipper reads nothing more

    def _ping(self) -> bool:
        c = _mqtt()
        try:
            c.connect("127.0.0.1", self.port, keepalive=10)
            c.loop_start()
            info = c.publish("workload/ping", b"", qos=1)
            info.wait_for_publish(CLIENT_TIMEOUT)
            return info.is_published()
        finally:
            c.disconnect()
            c.loop_stop()

    def stop(self) -> None:
        self.stop_leak()
        self._relay_running.set()
        if self._subscriber is not None:
            self._subscriber.disconnect()
            self._subscriber.loop_stop()
            self._subscriber = None
        if self.server is not None:
            self.server.stop()
        if self._relay is not None:
            self._relay.join(5)

    def client(self, primary: bool = False) -> Client:
        return MqttClient(self.port)

    def bulk_job(self, rng: random.Random, deadline: float) -> None:
        c = MqttClient(self.port)
        try:
            payload = rng.randbytes(300)
            for i in range(RETAINED):
                c.c.publish(f"registry/device/{i}", payload, qos=0, retain=True)
            c._publish("registry/done", b"", qos=1)
            late = _mqtt()
            got = [0]
            late.on_message = lambda *a: got.__setitem__(0, got[0] + 1)
            late.connect("127.0.0.1", self.port, keepalive=30)
            late.loop_start()
            late.subscribe("registry/#", qos=0)
            try:
                wait_until(lambda: got[0] >= RETAINED, max(1.0, deadline - time.monotonic()), "the retained catch-up")
            except WorkloadError:
                pass  # a slow catch-up is not a failure of the broker
            finally:
                late.disconnect()
                late.loop_stop()
        finally:
            c.close()

    def inject(self, failure: str, rng: random.Random, deadline: float) -> None:
        if failure == "deadlock":
            self._relay_running.clear()
        elif failure == "crash":
            assert self.server is not None
            self.server.kill_with(signal.SIGKILL)
        elif failure == "resource_leak":
            self.start_leak()
        else:
            raise ValueError(failure)

    def leak_once(self) -> None:
        """One client that opens a persistent session, subscribes and vanishes without a DISCONNECT."""
        client_id = f"abandoned-{len(self._leaked)}"
        c = _mqtt(client_id, clean_session=False)
        subscribed = threading.Event()
        c.on_subscribe = lambda *a: subscribed.set()
        try:
            c.connect("127.0.0.1", self.port, keepalive=30)
            c.loop_start()
            c.subscribe("sensors/#", qos=1)
            if subscribed.wait(CLIENT_TIMEOUT):
                self._leaked.append(client_id)
        finally:
            c.loop_stop()
            sock = c.socket()
            if sock is not None:
                sock.close()

    def recover(self, failure: str) -> None:
        if failure == "deadlock":
            self._relay_running.set()
        elif failure == "crash":
            self.stop()
            self.start()
        elif failure == "resource_leak":
            self.stop_leak()
            # the operator removes the stale sessions: a clean connect ends each
            for client_id in self._leaked:
                c = _mqtt(client_id, clean_session=True)
                try:
                    c.connect("127.0.0.1", self.port, keepalive=10)
                    c.loop_start()
                    c.disconnect()
                finally:
                    c.loop_stop()
            self._leaked.clear()
        wait_until(self._ping, 30.0, "mosquitto to answer again")
