"""``session_recorder``: every graph topic, as received (CDR bytes), into a rosbag2 MCAP bag.

Subscriptions are ``raw=True``; the bytes go to :class:`~ulel_session.bag.BagWriter`
unchanged. Publish time = the DDS source timestamp. Log time (``log_time`` parameter):

* ``sim`` (a lockstep session, the default when the session info says ``realtime: false``):
  the sample's own sim time, as rosbag2 records with ``use_sim_time`` following /clock
  (:class:`~ulel_session.bag.cdr.SampleTime`): ``ulel-bag info`` shows the simulated
  duration and ``ulel-bag play --clock`` replays the session's own time;
* ``receive`` (real time, or no session info): the DDS receive time (wall clock).

Provenance: the session info (plus ``start_time``, ``recorder`` options) goes into an MCAP
Metadata record when recording starts, and a clean close adds the end record, so a killed
recording reads as ``complete: false`` (:attr:`ulel_session.bag.BagReader.complete`).

Cost: a :class:`~ulel_session.polling.PollingNode`: it does not wake per message. Every
``poll_s`` it takes whatever each subscription holds and writes it in one go. In an
executor (tests) each callback drains its subscription the same way.

End of a lockstep session: on ``/session/done`` (the step count) the recorder keeps
spinning until its ``/joint_states`` count reaches that count and every topic has been
quiet for ``quiet_s`` (bounded by ``drain_timeout_s`` without a new sample), closes the bag
and exits 0. In real
time (session info ``realtime: true``; best-effort streams, a lost sample is never coming)
only the quiet time counts.
SIGINT/SIGTERM: the bag is closed cleanly (summary, footer, metadata.yaml).
"""
from __future__ import annotations

import json
import re
import sys
import time

from . import rt
from . import wire as W
from .bag import BagError, BagWriter, message_class
from .bag.cdr import SampleTime
from .bag.common import SESSION_INFO_KEY
from .bag_trace import graph_topics
from .polling import PollingNode, take_all
from .provenance import start_fields
from .rosenv import run_node

#: the publishers' QoS of a topic (a recorder subscribing with it gets everything)
qos_for = W.qos_for


def select_topics(table, topics=(), regex=''):
    """Topics of ``table`` picked by the list and/or regex (all when both are empty)."""
    if not topics and not regex:
        return dict(table)
    rx = re.compile(regex) if regex else None
    out = {}
    for t, ty in table.items():
        if (topics and t in topics) or (rx is not None and rx.search(t)) or t == W.SESSION_DONE:
            out[t] = ty
    return out


class SessionRecorder(PollingNode):
    """Records the graph topics into one bag; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__(W.RECORDER, **kwargs)
        p = self.option

        out = p('output_dir')
        name = p('bag_name')
        comp = p('compression')
        topics = p('topics')
        regex = p('topics_regex')
        split_d = p('split_duration_s')
        split_b = p('split_size_bytes')
        info = p('session_info')
        log_time = p('log_time')
        self.poll_s = p('poll_s')
        self.drain_timeout_s = p('drain_timeout_s')
        self.quiet_s = p('quiet_s')
        self.exit_on_done = p('exit_on_done')
        topics = [t for t in topics if t]
        if regex:
            re.compile(regex)
        try:
            doc = json.loads(info) if info else {}   # refuse a bad JSON at start
        except ValueError as exc:
            raise BagError(f'session_info: not JSON ({exc})') from None
        if not isinstance(doc, dict):
            raise BagError('session_info: not a JSON object')
        if log_time not in ('auto', 'sim', 'receive'):
            raise BagError(f"log_time: {log_time!r} is not 'auto', 'sim' or 'receive'")
        if log_time == 'auto':
            log_time = 'sim' if doc.get('realtime') is False else 'receive'
        self.time_base = log_time
        # a real-time session's data streams are best effort (samples may be lost by design,
        # counted as missing by the analysis): there the end is "quiet for quiet_s after
        # /session/done", not "every /joint_states sample in" (which waited out
        # drain_timeout_s after any lost sample)
        self.count_samples = doc.get('realtime') is not True
        self.realtime = doc.get('realtime') is True
        self.rt_priority = p('rt.priority')
        self.receive_priority = p('rt.lockstep_receive_priority')
        self.rt_warnings: list[str] = []
        if not self.poll_s > 0:
            raise BagError(f'poll_s: {self.poll_s!r} must be > 0')
        started = start_fields()
        if doc:
            doc = dict(doc, **{k: v for k, v in started.items() if k not in doc})
        text = json.dumps(doc) if doc else ''
        self.bag = BagWriter(out, name=name, compression=comp,
                             split_duration_s=split_d or None,
                             split_size_bytes=split_b or None,
                             custom_data={SESSION_INFO_KEY: text} if text else None,
                             session={'session_info': text, 'time_base': log_time,
                                      'start_time_ns': started['start_time_ns'],
                                      'recorder': json.dumps({'compression': comp,
                                                              'log_time': log_time})})
        period_ns = round(float(doc.get('dt') or 0.004) * 1e9)
        self.sample_time = SampleTime(period_ns) if log_time == 'sim' else None
        self.counts = {}
        self.done_count = None
        self.done_at = None
        self.last_rx = time.monotonic()
        self._subs = {}
        self._taps = []
        for topic, type_name in select_topics(graph_topics(), topics, regex).items():
            qos = qos_for(topic)
            cid = self.bag.add_topic(topic, type_name, qos)
            self.counts[topic] = 0
            self._subscribe(topic, type_name, qos, cid)
        self._timer = self.create_timer(0.05, self._check_done)
        self.get_logger().info(f'recording {len(self._subs)} topics into {out} '
                               f'(log time: {log_time})')

    def _subscribe(self, topic, type_name, qos, cid):
        cls = message_class(type_name)
        holder = []
        stamp = None if self.sample_time is None else self.sample_time.for_type(type_name)
        tap = (topic, holder, cls, cid, stamp, topic == W.SESSION_DONE)

        def on_msg(data, info):
            self._write(tap, data, info)
            self._drain(tap)

        holder.append(self.create_subscription(cls, topic, on_msg, qos, raw=True))
        self._subs[topic] = holder[0]
        self._taps.append(tap)

    def _write(self, tap, data, info):
        topic, _, cls, cid, stamp, is_done = tap
        src = info.get('source_timestamp') or 0
        if stamp is not None:
            self.bag.write(cid, data, stamp(data), src)
        else:
            rx = info.get('received_timestamp') or time.time_ns()
            self.bag.write(cid, data, rx, src or rx)
        if is_done:
            self._on_done(data, cls)
        self.counts[topic] += 1
        self.last_rx = time.monotonic()

    def _drain(self, tap) -> int:
        """Take and write everything the subscription of ``tap`` holds; returns the count."""
        topic, holder, cls, cid, stamp, is_done = tap
        sub = holder[0]
        write = self.bag.write
        n = 0
        for data, info in take_all(sub, cls):
            if is_done:
                self._write(tap, data, info)
                continue
            src = info['source_timestamp']
            if stamp is not None:
                write(cid, data, stamp(data), src)
            else:
                write(cid, data, info['received_timestamp'] or time.time_ns(), src)
            n += 1
        if n:
            self.counts[topic] += n
            self.last_rx = time.monotonic()
        return n

    def drain(self) -> int:
        """Take every subscription's pending messages into the bag (one poll of :func:`main`)."""
        return sum(self._drain(tap) for tap in self._taps)

    def run(self, ok=None) -> None:
        """Real time: the polling thread and the middleware's at SCHED_FIFO ``rt.priority``
        first. Lockstep, with ``rt.lockstep_receive_priority`` > 0 (for nodes stepping at
        ``rt.lockstep``): the polling thread at ``rt.priority``, the middleware's receive
        threads at that priority; else normal scheduling (the launcher nices it).

        Real time: at normal priority, a plotter's worth of busy processes beside a
        real-time session starved the recorder: 1,188 of 5,000 samples never reached the
        bag and it was stopped still draining its backlog 30 s after the end.

        Lockstep: nodes stepping at SCHED_FIFO (``rt.lockstep``) keep both cores busy, so a
        receive thread below them runs late, the socket overflows and every lost
        datagram is sent again by the writers (a repair per NACK, in the session's own
        processes): 130,000-230,000 datagrams dropped in a 30 s bridge session, then 3.9-6.1 s
        of draining after its end. Above them it only copies each datagram into the
        reader's queue, and the polling thread (``rt.priority``) writes the bag from there:
        no datagram dropped, 0.1-0.25 s of draining."""
        if self.rt_priority > 0 and (self.realtime or self.receive_priority > 0):
            mw = self.rt_priority if self.realtime else self.receive_priority
            for w in (rt.set_thread_priority(self.rt_priority),
                      rt.set_other_threads_priority(
                          mw, background=min(rt.BACKGROUND_PRIORITY, self.rt_priority))):
                if w:
                    self.rt_warnings.append(w)
                    self.get_logger().warning(w)
        super().run(ok)

    def poll(self) -> None:
        """One poll of :meth:`run`: take everything, close once the session is drained."""
        self.drain()
        self._check_done()

    def _on_done(self, data, cls):
        from rclpy.serialization import deserialize_message
        try:
            self.done_count = int(deserialize_message(data, cls).data)
        except (TypeError, ValueError):
            self.done_count = -1
        self.done_at = time.monotonic()

    def _check_done(self):
        if self.done_at is None or self.finished or not self.exit_on_done:
            return
        now = time.monotonic()
        js = self.counts.get(W.JOINT_STATES, 0)
        complete = (not self.count_samples or self.done_count is None or self.done_count < 0
                    or js >= self.done_count)
        quiet = now - self.last_rx >= self.quiet_s
        # counted from the newest sample taken: a recorder still taking its backlog (niced
        # behind busy processes) is not cut off while it makes progress
        timed_out = now - max(self.done_at, self.last_rx) > self.drain_timeout_s
        if (complete and quiet) or timed_out:
            if timed_out and not complete:
                self.get_logger().error(
                    f'drain timeout: /joint_states {js} of {self.done_count}')
            self.close()

    def close(self):
        """Close the bag (idempotent); the node is finished after this."""
        if not self.finished:
            self.finished = True
            meta = self.bag.close()
            self.get_logger().info(
                f'bag closed: {meta["message_count"]} messages in {self.bag.directory}')

def main(args=None):
    return run_node(SessionRecorder, args, W.RECORDER)


if __name__ == '__main__':
    sys.exit(main())
