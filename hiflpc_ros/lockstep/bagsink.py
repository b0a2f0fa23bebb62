"""A run's messages written to a bag as the plant and the controller publish them on the graph,
without a graph (`hiflpc simulate --bag`): the same topics, the same messages (from the same
generator as the plant node, plant.step_messages), log times = simulated publication times."""
from __future__ import annotations

from ..core.channels import SAMPLE_NS
from ..io import codec
from ..io.bag import BagWriter
from .plant import PlantOutputs, accumulators, sensor_noise, step_messages


class PlantBagSink:
    """Writes what the plant and the controller would publish for each lockstep period.

    Fed with `lockstep.Step`s (and the period's commands), this gives the same topics and
    messages as a recorded graph run; log times are the simulated publication times.
    """

    CONTROLLER_ID = 1   # the controller id and tokens (1, 2, ...) of a run without a graph

    def __init__(self, bag: BagWriter, cfg, namespace: str = ""):
        self.bag = bag
        self.token = 0
        self.B = codec.rosbags_backend()
        self.enc = codec.ObjectMessages(self.B)
        self.ns = "/" + namespace.strip("/") + "/" if namespace.strip("/") else "/"
        self.noise = sensor_noise(cfg)
        self.conn = {t.name: bag.add_topic(self.full(t.name), t.msgtype, t.qos)
                     for t in codec.TOPICS if t.publisher in ("plant", "controller")
                     and t.name not in ("plant_status", "/diagnostics")}

    def full(self, name: str) -> str:
        return name if name.startswith("/") else self.ns + name

    def _w(self, topic: str, k: int, msg) -> None:
        self.bag.write(self.conn[topic], k * SAMPLE_NS, msg)

    def request(self, k_from: int, k_until: int, measured, levels=None) -> None:
        self.token += 1
        self._w("sample_hold", k_from, codec.encode_sample_hold(
            self.B, k_from, k_until, measured, self.token,
            self.CONTROLLER_ID if self.token > 1 else 0, levels))

    def commands(self, k_from: int, k_until: int, events) -> None:
        self._w("commands", k_from, codec.encode_commands(
            self.B, k_from, k_until, events, token=self.token, controller=self.CONTROLLER_ID))

    def step(self, step, next_request) -> None:
        """One lockstep period: the request for the next one, then what the plant publishes."""
        if next_request is not None:
            self.request(*next_request)
        for k, topic, msg in step_messages(self.enc, step, self.noise):
            self._w(topic, k, msg)


class RunBagRecorder:
    """`on_block` for core.runner.run_open_loop (given `sim=`): writes the run's messages as
    the plant and the controller publish them on the graph (`hiflpc simulate --bag`)."""

    def __init__(self, bag: BagWriter, cfg, sim, end_k: int, batch_samples: int = 100):
        self._acc = accumulators
        self.sink = PlantBagSink(bag, cfg)
        self.sim = sim
        self.end_k = int(end_k)
        self.outputs = PlantOutputs(cfg, batch_samples, accumulators(sim), sim.k)
        self.sink.request(sim.next_sample, min(sim.period_end(), self.end_k), None)

    def __call__(self, block, events) -> None:
        k_from, k_until = block.k0, block.k0 + block.n
        self.sink.commands(k_from, k_until, events)
        final = k_until >= self.end_k
        step = self.outputs.feed(block, self._acc(self.sim), self.sim.k, final)
        nxt = None
        if not final:
            nxt = (k_until, min(self.sim.period_end(), self.end_k),
                   tuple(float(x) for x in block.measured[-1]),
                   tuple(float(x) for x in block.commands[-1]))
        self.sink.step(step, nxt)
