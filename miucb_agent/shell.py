"""The robot-agent process shell: moves bytes and time around the deterministic AgentCore.

Zenoh callbacks only put raw samples on a queue; the main thread decodes and validates them,
plans, acts and publishes. In lockstep the calls into the core happen in exactly the order
`deploy.simulate` makes them, so a fault-free multi-process mission reproduces an in-process one.

Nothing here blocks on the network for long: waits are bounded, and while waiting the inbox keeps
being drained. The shell wires the bus and runs the mission; the parts it is made of are
`inbox` (the queue, the checks, the rejection counts), `outbox` (what it keeps and answers for
teammates), `gather` (the lockstep waits for teammates' messages, with pulls from their
outboxes), `reconcile` (the readings a partition or a lapsed lease kept from it, fetched
afterwards) and `world_link` (the clock, and step requests retried while the world restarts).
"""

from __future__ import annotations

import logging
import os
import resource
import threading
import time

import msgpack

from miucb_world.kernel.bus import Bus, Declaration
from miucb_world.kernel.checks import Rejections, decode_strict
from miucb_world.kernel.regions import Regions
from miucb_world.kernel.scenario import RuntimeSpec, Scenario
from miucb_world.kernel.sensing import HOLD, reply_to_result
from miucb_world.kernel.wire import MAX_PAYLOAD, Clock, Keys, ProtocolError, encode, fingerprint

from .core import AgentCore, split_budget
from .gather import Among, Gatherer
from .inbox import Inbox, check_from, kind_of
from .listening import Hearing
from .outbox import RELAY_MAX, Outbox, belief_snapshot, read_belief, read_relay
from .protocol import BeliefMsg, ConfirmationMsg, PlanMsg, ReadingMsg, StateMsg, TeamContext
from .reconcile import SETTLE, Reconciler, expected_last, keep_serving
from .world_link import Behind, MissionOver, Revoked, WorldGone, WorldLink

log = logging.getLogger("miucb.agent")

# reconciliation passes at most in a step, with a listening radius, for the readings that came
# due in it (each pass takes up to a relay page, RELAY_MAX, of each teammate's)
LATE_PASSES = 16
# seconds between asks for the world's full clock while only its heartbeats come (the step's
# announcement was missed): each ask is a query round trip
ASK_FULL = 0.5


class AgentShell:
    """One robot's process: its bus, its inbox and outbox, and the mission loop around its
    core."""

    def __init__(self, scenario: Scenario, robot: str, seed: int, bus: Bus, mission: str,
                 runtime: RuntimeSpec, rejoin: bool = False, regions: Regions | None = None):
        self.scenario = scenario
        self.robot = robot
        self.core = AgentCore(scenario, robot, seed)
        self.bus = bus
        self.keys = Keys(mission)
        self.runtime = runtime
        self.rejoin = rejoin
        regions = regions if runtime.clock == "lockstep" else None
        self.config = fingerprint(scenario, seed, runtime.clock, regions)
        # with a listening radius (docs/protocol.md, "Listening radius"): whose plans and
        # readings this robot takes in, its subscriptions by region, and the readings heard
        # (from the ring of regions subscribed beyond those listened to) but not yet due
        self.hearing = None if regions is None else Hearing(regions, robot)
        self.subs: dict[str, list[Declaration]] = {}
        self.held: dict[tuple[str, int], tuple[ReadingMsg, bytes]] = {}
        self.team = {r.id for r in scenario.robots}
        self.teammates = sorted(self.team - {robot}, key=[r.id for r in scenario.robots].index)
        self.present = set(self.teammates)  # alive: we wait for their readings
        self.planning = set(self.teammates)  # alive and past their (re)join: we wait for plans
        # back by liveliness token only: present once a message of theirs verified (a token is
        # unsigned, so alone it can mark a departure but never an arrival)
        self.joining: set[str] = set()
        self.revoked: set[str] = set()  # teammates whose keys a newer roster revoked: gone
        self.disturbed = False  # a teammate left while the mission ran (out of reach, down)
        self.inbox = Inbox()
        self.plans: dict[tuple[int, int], dict[str, PlanMsg]] = {}
        self.readings: dict[int, dict[str, ReadingMsg]] = {}
        # the latest step each teammate is known to have acted in (from its readings and plans):
        # a teammate past step s without a message for s in its outbox did not act (or plan) in s
        self.acted_upto: dict[str, int] = {}
        self.fused_upto = -1  # last step whose readings were fused (lockstep)
        self.outbox = Outbox(scenario, robot)
        self.rejected = Rejections(bus, log)  # also on Zenoh threads (the queryables)
        # the belief queryable copies on a Zenoh thread: the main thread changes the belief
        # only under this lock, so a snapshot never has a reading's counts without its key
        self._belief_lock = threading.Lock()
        self.ctx = TeamContext(scenario, self.core.grid)
        self.world = WorldLink(bus, self.keys, robot, self.ctx, runtime, self.config,
                               self.rejected.add)
        self.gatherer = Gatherer(self.teammates, self.acted_upto, self.world, runtime,
                                 self._pull, self.pump)
        self.reconciler = Reconciler(self.teammates, self.keys, self.ctx, self._ask,
                                     self._fuse_late, self.rejected.add)
        self.msgs_in = self.msgs_out = 0
        self.credited = 0  # targets the world credited to this robot (its own confirmations)
        self.bytes_in = self.bytes_out = 0  # payload bytes, for `miucb bench --scale`
        # clock / plan / ... -> [messages, bytes] in since the mission started
        self.by_kind: dict[str, list[int]] = {}
        self.rate = 0.0
        self.planning_cpu = 0.0  # CPU seconds in the planner (`_think`), for the scale bench
        self.last_plan = time.monotonic()
        self.last_asked = float("-inf")  # when a teammate last asked our outbox (Zenoh thread)

    # ---- queryables: answered on Zenoh threads ---------------------------------------------------
    def _on_outbox(self, key: str, payload: bytes | None) -> bytes | None:
        self.last_asked = time.monotonic()
        try:
            return self.outbox.answer(payload)
        except ProtocolError as e:
            self.rejected.add(e)
            return None

    def _on_belief(self, key: str, payload: bytes | None) -> bytes | None:
        if payload:  # a belief request carries nothing
            self.rejected.add(ProtocolError("BeliefQuery", f"a payload of {len(payload)} "
                                            "bytes (a belief request is empty)"))
            return None
        # read on a Zenoh thread while the main thread may fuse
        return belief_snapshot(self.robot, self.core, self._belief_lock, self.ctx)

    # ---- inbox ----------------------------------------------------------------------------------
    def pump(self, timeout: float = 0.0) -> None:
        """Handle everything queued; wait up to `timeout` for the first item."""
        for item in self.inbox.take(timeout):
            self._handle(*item)
        self.world.check_there()

    def on_revoked(self, identities) -> None:
        """A newer roster revoked `identities` (a signing bus's thread: only hands over)."""
        for i in identities:
            if i.startswith("robot:"):
                self.inbox.queue.put(("revoked", self.keys.alive(i[len("robot:"):]), None))

    def _handle(self, kind: str, key: str, payload: bytes | None) -> None:
        if kind == "revoked":
            who = self.keys.who(key)
            if who == self.robot:
                raise Revoked(f"robot {who}'s key is revoked in the mission's roster: "
                              "leaving the mission")
            if who in self.teammates and who not in self.revoked:
                log.warning("teammate %s is revoked: its messages are refused from now on", who)
                self._liveliness("leave", who)  # gone, as a departed teammate is
                self.revoked.add(who)
            return
        if kind in ("join", "leave"):
            self._liveliness(kind, self.keys.who(key))
            return
        if key.startswith(self.keys.robot(self.robot, "")):
            return  # our own publication, looped back by the subscription to robot/*/...
        topic = self.keys.topic(key)
        self.msgs_in += 1
        self.bytes_in += len(payload or b"")
        tally = self.by_kind.setdefault("clock" if key == self.keys.clock else topic or "other",
                                        [0, 0])
        tally[0] += 1
        tally[1] += len(payload or b"")
        try:
            if kind == "oversize":
                raise ProtocolError(kind_of(key), f"payload on {key} exceeds {MAX_PAYLOAD} "
                                    "bytes")
            if key == self.keys.clock:
                self.world.on_clock(payload)
            elif topic == "plan":
                self._accept_plan(decode_strict(PlanMsg, payload), key)
            elif topic == "detections":
                m = decode_strict(ReadingMsg, payload)
                self._accept_reading(m, key, payload)
                self.outbox.keep_heard(m, payload)
            elif topic == "confirmations":
                # checked and counted only: the same cells come in the sender's reading
                # (task_hits), which is what gets fused, at the lockstep point, so runs stay
                # reproducible
                check_from(decode_strict(ConfirmationMsg, payload), key, self.keys, self.ctx)
            else:
                return
        except ProtocolError as e:
            self.rejected.add(e)
            return
        self._back(self.keys.who(key))

    def _back(self, who: str) -> None:
        """`who` spoke (a message or an answer of its own, its signature verified in a signed
        mission): a teammate back by its token is present again."""
        if who in self.joining:
            self.joining.discard(who)
            log.info("teammate %s is back", who)
            self.present.add(who)  # its plans are awaited once it acts again
            self.core.planner.rejoin(who)

    def _liveliness(self, kind: str, who: str) -> None:
        if who == "world":
            self.world.on_token(kind)
            return
        if who not in self.teammates or who in self.revoked:
            return
        if kind == "leave" and who in self.present:
            clock = self.world.clock
            ending = clock is not None and (
                clock.state == "done" or clock.step >= self.scenario.mission.steps)
            (log.info if ending else log.warning)("teammate %s is gone: planning without it",
                                                  who)
            self.disturbed = self.disturbed or not ending
            self.present.discard(who)
            self.planning.discard(who)
            self.core.planner.forget(who)
        elif kind == "leave":
            self.joining.discard(who)
        elif kind == "join" and who not in self.present:
            self.joining.add(who)  # present once it speaks (see _handle)

    def _accept_plan(self, m: PlanMsg, key: str) -> None:
        check_from(m, key, self.keys, self.ctx)
        self._moved_to(m.robot, m.step)  # a plan from step s is made after acting in s
        if self.runtime.clock == "realtime":
            self.core.on_plan(m.to_core())
        else:
            self.plans.setdefault((m.step, m.round), {})[m.robot] = m

    def _accept_reading(self, m: ReadingMsg, key: str, raw: bytes | None = None) -> None:
        check_from(m, key, self.keys, self.ctx)
        self._moved_to(m.robot, m.seq)
        if m.robot in self.present and m.robot not in self.planning:
            self.planning.add(m.robot)  # a rejoined teammate that acts again will plan again
        if self.hearing is not None and m.seq <= self.fused_upto \
                and (m.robot, m.seq) not in self.hearing.due:
            # fused if its region comes within hearing
            self.held[(m.robot, m.seq)] = (m, encode(m) if raw is None else raw)
        elif self.runtime.clock == "realtime" or m.seq <= self.fused_upto:
            with self._belief_lock:
                fresh = self.core.on_reading(m.to_core())  # late, or real time: fuse it now
            if fresh:
                self.core.refresh()
        else:
            self.readings.setdefault(m.seq, {})[m.robot] = m

    def _moved_to(self, robot: str, step: int) -> None:
        if step > self.acted_upto.get(robot, -1):
            self.acted_upto[robot] = step

    # ---- teammates' outboxes --------------------------------------------------------------------
    def _query_outbox(self, robot: str, want: list) -> bytes | None:
        """One request to a teammate's outbox (None: no answer, out of reach for now)."""
        return self.bus.query(self.keys.robot(robot, "outbox"), msgpack.packb(want), timeout=0.5)

    def _pull(self, robot: str, topic: str, want: list) -> None:
        """Ask a teammate's outbox for a message we should have had by now."""
        raw = self._query_outbox(robot, want)
        if raw:  # b"": it has no such message
            self._handle("sample", self.keys.robot(robot, topic), raw)

    def _ask(self, who: str, want: list) -> bytes | None:
        """Teammate `who`'s outbox answer to `want` (None: no answer); one that answers is
        back."""
        raw = self._query_outbox(who, want)
        if raw is not None:
            self._back(who)  # it answered
        return raw

    # ---- publishing -----------------------------------------------------------------------------
    def _publish(self, topic: str, payload: bytes, reliable: bool, outbox_key: tuple) -> None:
        self.outbox.put(outbox_key, payload)
        if self.hearing is not None and topic in ("plan", "detections"):  # under our region
            topic = f"{topic}/{self.hearing.regions.region_of(self.core.pose)}"
        self.bus.publish(self.keys.robot(self.robot, topic), payload, reliable=reliable)
        self.msgs_out += 1
        self.bytes_out += len(payload)

    def publish_plan(self, round_: int) -> None:
        m = PlanMsg.from_core(self.core.plan(), round_)
        self._publish("plan", encode(m), self.runtime.clock == "lockstep",
                      ("plan", m.step, m.round))
        self.last_plan = time.monotonic()

    def publish_reading(self, reading, new_confirmations: tuple[int, ...]) -> None:
        m = ReadingMsg.from_core(reading)
        raw = encode(m)
        self._publish("detections", raw, True, ("reading", m.seq))
        self.outbox.keep(m.seq, raw)
        if new_confirmations:
            c = ConfirmationMsg(robot=self.robot, step=m.seq, cells=list(new_confirmations))
            self._publish("confirmations", encode(c), True, ("confirmation", m.seq))

    def publish_state(self) -> None:
        c = self.core
        s = StateMsg(robot=self.robot, roles=list(c.spec.roles), step=c.step, pose=c.pose,
                     distance=c.distance, iterations_per_s=self.rate,
                     plan_age_s=time.monotonic() - self.last_plan, msgs_in=self.msgs_in,
                     msgs_out=self.msgs_out, rejected=self.rejected.counts(),
                     faults=getattr(self.bus, "fault_counters", dict)(),
                     confirmed=int(c.belief.confirmed.sum()),
                     wait_timeouts=self.gatherer.timeouts, belief_digest=c.belief.digest(),
                     credited=self.credited, queues=self._queues())
        self.bus.publish(self.keys.robot(self.robot, "state"), encode(s), reliable=False)

    def _queues(self) -> dict[str, int]:
        o = self.outbox
        return {"inbox": self.inbox.queue.qsize(),
                "outbox": o.size(),
                "plans": sum(len(v) for v in self.plans.values())}

    # ---- acting ---------------------------------------------------------------------------------
    def _idle(self) -> None:
        """While the world does not answer: plan on (in real time), drain the inbox."""
        if self.runtime.clock == "realtime":
            self._think(20)
        self.pump(timeout=0.02)
        self.world.check_over()

    def _belief_reply(self, raw: bytes) -> BeliefMsg | None:
        """A teammate's belief snapshot, decoded and checked; None if bad."""
        try:
            m = read_belief(raw, self.ctx)
        except ProtocolError as e:
            self.rejected.add(e)
            return None
        return m

    def _step(self, step: int, action: int, terms: tuple[float, float] | None = None):
        reply = self.world.act(step, action, self._idle, terms)
        result = reply_to_result(reply)
        with self._belief_lock:
            reading = self.core.observe(result, action if step > 0 else None)
            # the world's record, not this process's count (which restarts from 0 with it)
            self.core.distance = reply.distance
        # stale buffers from steps we will never wait for again
        for old in [k for k in self.plans if k[0] < self.core.step - 1]:
            del self.plans[old]
        self.credited += len(result.new_confirmations)
        self.publish_reading(reading, result.new_confirmations)
        return reading

    def _recover_belief(self) -> None:
        """A restarted robot takes a present teammate's fused belief (it includes every reading
        the team made while this robot was down)."""
        for r in self.teammates:
            raw = self.bus.query(self.keys.robot(r, "belief"), b"", timeout=2.0)
            if raw is None:
                continue
            m = self._belief_reply(raw)
            if m is None:
                continue
            with self._belief_lock:
                self.core.belief.adopt(m.n_pos, m.n_neg, m.confirmed, m.empty, m.seen,
                                       m.obstacles)
            self.core.refresh()
            log.info("recovered the team's belief from %s (step %d, digest %s)", r, m.step,
                     self.core.belief.digest())
            return
        log.warning("no teammate could share its belief: starting from the prior")

    def _recover_own(self) -> None:
        """A restarted robot gathers the readings it made before the restart from what its
        teammates in reach heard of them (their relays, page by page), fuses those the
        recovered belief lacks and keeps them all in its outbox again, so that a teammate that
        missed one still gets it from it: its outbox is served only after this, and a
        teammate takes a step below the last reading its relay holds without one as a step
        it did not act in (`Reconciler._from_sender`)."""
        got: dict[int, tuple[ReadingMsg, bytes]] = {}
        for r in self.teammates:
            since = 0
            for _ in range(self.scenario.mission.steps // RELAY_MAX + 2):
                raw = self._query_outbox(r, ["relay", self.robot, since])
                if raw is None:
                    break
                try:
                    msgs = read_relay(raw, r, self.robot, since, self.ctx)
                except ProtocolError as e:
                    self.rejected.add(e)
                    break
                got.update((m.seq, (m, b)) for m, b in msgs)
                if len(msgs) < RELAY_MAX:
                    break
                since = max(m.seq for m, _ in msgs) + 1
        fresh = 0
        with self._belief_lock:
            for seq in sorted(got):
                m, raw = got[seq]
                fresh += self.core.on_reading(m.to_core())
                self.outbox.keep(seq, raw)
        if fresh:
            self.core.refresh()
        log.info("gathered %d of its own readings from before the restart from its teammates "
                 "(%d not in the recovered belief)", len(got), fresh)

    # ---- the mission ----------------------------------------------------------------------------
    def run(self) -> None:
        k = self.keys
        if self.hearing is None:
            self.bus.subscribe(k.robots("plan"), self.inbox.on_sample)
            self.bus.subscribe(k.robots("detections"), self.inbox.on_sample)
        else:
            self._subscribe_near(self.core.pose)
        self.bus.subscribe(k.robots("confirmations"), self.inbox.on_sample)  # checked, counted
        self.bus.subscribe(k.clock, self.inbox.on_sample)
        if not self.rejoin:  # a rejoining robot serves its outbox once it holds its own past
            self.bus.serve(k.robot(self.robot, "outbox"), self._on_outbox)
        self.bus.serve(k.robot(self.robot, "belief"), self._on_belief)
        self.bus.watch(k.alive_all, self.inbox.on_join, self.inbox.on_leave)
        self.bus.declare_token(k.alive(self.robot))
        age = process_age()
        log.info("agent %s up (%s), waiting for the world%s", self.robot,
                 "+".join(self.core.spec.roles),
                 "" if age is None else f"; started in {age:.2f} s")
        try:
            deadline = time.monotonic() + self.runtime.startup_timeout
            while self.world.clock is None or self.world.clock.state == "waiting":
                self.pump(timeout=0.1)
                if self.world.clock is None and time.monotonic() > deadline:
                    raise WorldGone(f"no world after {self.runtime.startup_timeout:g} s")
            self.by_kind = {}  # what came while the team gathered is not the mission's
            self.world.check_over()
            if self.rejoin:
                self._recover_belief()
                self._recover_own()
                self.bus.serve(k.robot(self.robot, "outbox"), self._on_outbox)
            if self.runtime.clock == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        except MissionOver:
            pass
        self._settle()
        self.publish_state()
        gaps = self.reconciler.never_fused(self._seen(), self.acted_upto)
        if gaps:
            log.info("readings never fused: %s", gaps)
        rejected = self.rejected.counts()
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(rejected.items()))
        log.info("mission over at step %d: %.1f m travelled, %d messages in, %d out, "
                 "%d rejected%s, %d waits timed out; belief %s, %d confirmed", self.core.step,
                 self.core.distance, self.msgs_in, self.msgs_out, sum(rejected.values()),
                 f" ({kinds})" if kinds else "", self.gatherer.timeouts,
                 self.core.belief.digest(), int(self.core.belief.confirmed.sum()))
        use = resource.getrusage(resource.RUSAGE_SELF)
        log.info("planning: %.2f s of CPU in the planner, %d rollouts", self.planning_cpu,
                 self.core.planner.iterations)
        log.info("traffic: %d payload bytes in, %d out; peak RSS %.1f MiB; CPU %.1f s",
                 self.bytes_in, self.bytes_out, use.ru_maxrss / 1024,
                 use.ru_utime + use.ru_stime)
        kinds = self.by_kind.values()
        log.info("traffic in while the mission ran: %d messages, %d payload bytes (%s)",
                 sum(n for n, _ in kinds), sum(b for _, b in kinds),
                 ", ".join(f"{k} {n} msgs {b} B" for k, (n, b) in sorted(self.by_kind.items())))

    def _fuse_step(self, step: int) -> None:
        if self.hearing is not None:
            self._fuse_heard(step)
            return
        have = self.gatherer.gather(self.readings.setdefault(step, {}), self.present,
                                    "detections", ["reading", step], f"step-{step} readings",
                                    step + 1, finish=True)
        with self._belief_lock:
            for r in self.teammates:
                if r in have:
                    self.core.on_reading(have[r].to_core())
        self.readings.pop(step, None)
        self.fused_upto = step
        self._reconcile(step)
        self.core.refresh()

    def _fuse_heard(self, step: int) -> None:
        """`_fuse_step` with a listening radius: the readings of step `step` from the teammates
        standing in a region within hearing when the step closed (the world's clock says where
        each stood), and those made earlier in a region that has just come within hearing
        (held here if heard before, else pulled by reconciliation); the rest is held, not
        fused (`deploy.simulate.Listening` makes the same choice)."""
        where = self._where_after(step)
        if step > self.fused_upto + 1:  # started again, or the world went on without us
            self._learn_where(step)
        near, earlier = self.hearing.step(step, self.core.pose, where)
        have = self.gatherer.gather(self.readings.setdefault(step, {}), Among(self.present, near),
                                    "detections", ["reading", step], f"step-{step} readings",
                                    step + 1, finish=True)
        with self._belief_lock:
            for k in earlier:
                if k in self.held:
                    self.core.on_reading(self.held.pop(k)[0].to_core())
        late = [k for k in earlier if k not in self.core.belief.seen]
        for r, q in late:  # the world's clock of step q says r stood there: r acted in q
            self._moved_to(r, q)
        self.reconciler.reopen(late)
        with self._belief_lock:
            for r in self.teammates:
                if r in have:
                    if r in near:
                        self.core.on_reading(have[r].to_core())
                    else:
                        self.held[(r, step)] = (have[r], encode(have[r]))
        self.readings.pop(step, None)
        self.fused_upto = step
        self._reconcile(step)
        for _ in range(LATE_PASSES):  # a pass fetches at most a relay page of a teammate's
            if all(k in self.core.belief.seen for k in late):  # readings: more come due
                break  # at once when a region it stood in long comes within hearing
            self._reconcile(step)
        self.core.refresh()
        self._subscribe_near(self.core.pose)

    def _learn_where(self, step: int) -> None:
        """The clocks of the steps before `step` were not heard here (a robot started again,
        or one the world went on without): where the team stood as each closed, from the
        world's record, so that the readings made then come due when their region comes
        within hearing, as they would have."""
        deadline = time.monotonic() + self.runtime.wait_timeout
        while (where := self.world.fetch_where()) is None or where.upto < step - 1:
            self.world.check_there()
            if time.monotonic() > deadline:
                log.warning("the world did not say where the team stood before step %d "
                            "within %.0f s: readings made then may never come due here", step,
                            self.runtime.wait_timeout)
                return
            self.pump(timeout=0.2)
        n = self.hearing.learn(where.runs, step - 1)
        log.info("learnt from the world where the team stood in steps 0 to %d: %d readings "
                 "made then, due once their regions come within hearing", step - 1, n)

    def _where_after(self, step: int) -> dict[str, str]:
        """The region each robot stood in when step `step` closed: from the first clock past it
        (the world opens step + 1, or ends the mission at `step`)."""
        deadline = time.monotonic() + self.runtime.wait_timeout
        asked = float("-inf")

        def past(c: Clock | None) -> bool:
            return c is not None and (c.step > step or c.state == "done")

        while True:
            if past(self.world.full) and self.world.full.regions:
                return self.world.full.regions
            if past(self.world.clock) and time.monotonic() - asked >= ASK_FULL:
                self.world.fetch_full()  # a heartbeat says the step closed: its announcement
                asked = time.monotonic()  # was missed (the ask may wait its whole timeout)
                continue  # the answer is checked at the top; the next ask waits ASK_FULL
            if time.monotonic() > deadline:
                log.warning("no clock past step %d after %.0f s: fusing without it", step,
                            self.runtime.wait_timeout)
                return {} if self.world.full is None else self.world.full.regions
            self.pump(timeout=0.02)

    def _subscribe_near(self, pose: tuple[float, float]) -> None:
        """Subscribe to plans and readings of the regions near `pose`, and drop the rest."""
        want = self.hearing.regions.subscribed(pose)
        for g in [g for g in self.subs if g not in want]:
            for d in self.subs.pop(g):
                d.undeclare()
        for g in sorted(want - self.subs.keys()):
            self.subs[g] = [self.bus.subscribe(self.keys.robots(f"{t}/{g}"),
                                               self.inbox.on_sample)
                            for t in ("plan", "detections")]

    def _reconcile(self, upto: int) -> None:
        """A reconciliation pass over the readings up to step `upto` (see reconcile.py)."""
        self.reconciler.reconcile(upto, self._seen(), self.present, self.joining,
                                  self.acted_upto)

    def _seen(self):
        """The belief's fused keys, as reconciliation must see them (with a listening radius,
        a reading not due counts as held)."""
        seen = self.core.belief.seen
        return seen if self.hearing is None else self.hearing.covered(seen)

    def _final(self) -> tuple[int, set[str] | None]:
        """The mission's last step, and the robots that acted in it (their readings of it
        exist) as the world's last clock names them; None if that clock has not come."""
        clock = self.world.clock
        if clock is not None and clock.state == "done":
            return clock.step, set(clock.acted)
        return max(self.core.step, clock.step if clock else 0), None

    def _settle(self) -> None:
        """After the last step, reconciliation passes until every teammate's readings up to
        the last step it acted in (the world's last clock says who acted in the last step) are
        fused here or given up on, for SETTLE seconds at most. Then it stays for its teammates,
        within the same deadline: until QUIET seconds pass without a request to its outbox
        (they lack readings it has or relays), and, if it saw faults (a teammate gone, a
        reading fused late), for at least QUIET seconds, as a teammate that has only just come
        back in reach may not have asked yet. A fault-free mission has nothing missing and
        nobody asking, so it ends at once."""
        end = time.monotonic() + SETTLE
        try:
            while True:
                self.pump()
                final, acted = self._final()
                for r in acted or ():
                    self._moved_to(r, final)  # the world's word: it acted in the last step
                last = expected_last(self.teammates, final, acted, self.acted_upto)
                exists = {(r, final) for r in acted or ()}
                seen = self._seen()
                if self.reconciler.missing(seen, last):
                    self.reconciler.reconcile(final, seen, self.present, self.joining, last,
                                              exists)
                    self.core.refresh()
                if not self.reconciler.missing(seen, last) or time.monotonic() >= end:
                    break
                self.pump(timeout=0.1)
            # with a listening radius, teammates pull what comes due to them in the last step
            # (a region they came to listen to) as a matter of course: stay for them too
            faults = self.disturbed or self.reconciler.reconciled > 0 or self.hearing is not None
            settled = time.monotonic()
            while keep_serving(time.monotonic(), end, settled, self.last_asked, faults):
                self.pump(timeout=0.1)  # the queryables answer on Zenoh threads meanwhile
        except WorldGone:
            pass  # the mission is over; the world need not be there

    def _fuse_late(self, msgs: list[tuple[ReadingMsg, bytes]]) -> int:
        """Fuse readings reconciliation fetched, keeping each new one to relay; how many were
        new. A reading of step s shows that its sender acted in s. The caller refreshes the
        core's values once, after a pass."""
        fresh = 0
        with self._belief_lock:
            for m, raw in msgs:
                self._moved_to(m.robot, m.seq)
                if self.hearing is not None and (m.robot, m.seq) not in self.hearing.due:
                    self.held[(m.robot, m.seq)] = (m, raw)
                    continue
                if self.core.on_reading(m.to_core()):
                    fresh += 1
                    self.outbox.keep_heard(m, raw)
        return fresh

    def _wait_open(self, step: int) -> None:
        while self.world.clock.step < step or self.world.clock.state != "running":
            self.world.check_over()
            self.pump(timeout=0.05)

    def _think(self, n: int) -> None:
        t0, n0, c0 = time.perf_counter(), self.core.planner.iterations, time.thread_time()
        self.core.think(n)
        dt = time.perf_counter() - t0
        self.planning_cpu += time.thread_time() - c0
        if dt > 0:
            self.rate = 0.8 * self.rate + 0.2 * (self.core.planner.iterations - n0) / dt

    def _run_lockstep(self) -> None:
        """The same calls as `deploy.simulate`, in the same order, with waits between them."""
        p = self.scenario.planner
        budget = split_budget(p.iterations, p.rounds)
        step = self.world.clock.step if self.rejoin else 0
        while True:
            try:
                self._step(step, HOLD)  # the start look; or, (re)joining, a HOLD in the open step
                self._fuse_step(step)
                break
            except Behind as e:
                step = e.open_step
        while True:
            step += 1
            self._wait_open(step)
            try:
                for rnd, n in enumerate(budget):
                    self._think(n)
                    self.publish_plan(rnd)
                    at = self.core.planner.root_step
                    heard = self.planning if self.hearing is None \
                        else Among(self.planning, self.hearing.near)
                    have = self.gatherer.gather(self.plans.setdefault((at, rnd), {}),
                                                heard, "plan", ["plan", at, rnd],
                                                f"round-{rnd} plans", at + 1)
                    for r in self.teammates:
                        if r in have and r in heard:
                            self.core.on_plan(have[r].to_core())
                    self.plans.pop((at, rnd), None)
                self._step(step, self.core.decide(), self.core.plan_terms())
            except Behind as e:  # the team went on without us: hold in the open step
                log.warning("behind: step %d is closed, the world is at %d", step, e.open_step)
                step = e.open_step
                self._step(step, HOLD)
            self._fuse_step(step)
            self.publish_state()

    def _run_realtime(self) -> None:
        rt = self.runtime
        done_step = self.world.clock.step if self.rejoin else 0
        try:
            self._step(done_step, HOLD)
        except Behind as e:  # up later than the world's first period: the next one is open
            done_step = e.open_step - 1
        self.core.refresh()
        while True:
            self.pump()
            self.world.check_over()
            if self.world.clock.step > done_step:
                done_step = self.world.clock.step
                try:
                    self._step(done_step, self.core.decide(), self.core.plan_terms())
                    self._reconcile(done_step - 1)
                    self.core.refresh()
                except Behind as e:  # too late for that step: the next one is open
                    done_step = e.open_step - 1
                self.publish_state()
            self._think(50)
            if time.monotonic() - self.last_plan >= 1.0 / rt.plan_rate:
                self.publish_plan(0)



def process_age() -> float | None:
    """Seconds since this process started (Linux /proc; None elsewhere): an agent's start-up
    time: imports (numba's too), Zenoh session, planner; its compiled kernel may still be loading
    in the warm-up thread."""
    try:
        with open("/proc/self/stat") as f:
            start = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            up = float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    return max(0.0, up - start / os.sysconf("SC_CLK_TCK"))
