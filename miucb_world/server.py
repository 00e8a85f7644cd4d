"""The world-server process: owns the ground truth, answers each robot's step query, runs the
mission clock, and writes the ledger and the results.

Lockstep: step t is open until every live robot has acted in it; then the world opens t + 1, or
ends the mission (all steps done, or every target confirmed unless
`mission.end_when_all_confirmed` is false). Real time: a step every `period`
seconds; a robot that did not act in a step simply held still.

The query handler runs on a Zenoh thread and does the (short) world update under a lock; the
main thread only keeps time, watches liveliness and publishes the clock.

A world that crashed is restarted with `resume`: the open step, poses, distances, confirmations
and history come back from the ledger, and the replies of the open step are regenerated (sensing
is seeded per robot and step), so a robot retrying its step gets the very reply it missed. The
perception failures' records (lost confirmations, obstacles discovered) and the mechanism
metrics' (each target's readings, the scouts' coverage) are re-derived the same way, by replaying
every recorded look.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

from .kernel import numerics
from .kernel.bus import Bus
from .kernel.checks import Rejections, decode_strict
from .kernel.regions import Regions
from .kernel.scenario import RuntimeSpec, Scenario
from .kernel.sensing import HOLD, StepResult
from .kernel.wire import (
    Clock,
    Keys,
    Pose2,
    ProtocolError,
    Status,
    StepReply,
    StepRequest,
    Where,
    encode,
    fingerprint,
)
from .ledger import Ledger
from .progress import Event, Progress, append_event
from .results import MissionResult, StepRecord, step_record
from .world import Confirmation, World

log = logging.getLogger("miucb.world")


HEARTBEAT = 0.2  # seconds between clock re-publications (late joiners and lost samples)
# while a lockstep mission runs: every step change is announced at once, in full, so the
# re-publications in between only say the world is there, and can be rare and small (a robot
# that missed an announcement asks for the full clock: `on_clock_query`)
HEARTBEAT_RUNNING = 1.0
START_GRACE = 0.5  # seconds after the last robot joined, for its subscriptions to propagate


class WorldServer:
    def __init__(self, scenario: Scenario, seed: int, bus: Bus, mission: str,
                 runtime: RuntimeSpec, ledger: Ledger | None = None, resume: bool = False,
                 events: Path | None = None, regions: Regions | None = None):
        self.scenario = scenario
        self.seed = seed
        self.world = World(scenario, seed)
        self.bus = bus
        self.keys = Keys(mission)
        self.runtime = runtime
        self.ledger = ledger
        self.events_file = events  # --events: progress for the launcher (miucb_world/progress)
        self.regions = regions if runtime.clock == "lockstep" else None
        self.config = fingerprint(scenario, seed, runtime.clock, self.regions)
        self.closed_regions: dict[str, str] = {}
        # with a radius, where every robot stood as each step closed, as runs of (first step,
        # region): served on `world/where` to a robot started again mid-mission
        self.where: dict[str, list[tuple[int, str]]] = {}
        self.where_upto = -1
        self._announced: tuple[int, str] | None = None  # (step, state) of the last full clock
        self._note_regions()  # the start poses, for the start look (step 0)
        self.lock = threading.Lock()
        self.events: queue.Queue[tuple[str, str]] = queue.Queue()
        self.robots = [r.id for r in scenario.robots]
        self.alive: set[str] = set()
        # robots waited for once running: those present at the start, and any that joined
        # later only once a verified step request of theirs came (a liveliness token is
        # unsigned: alone it can mark a departure, never an arrival)
        self.heard: set[str] = set()
        # the step open when each robot left: a request of one that left, for that step or an
        # earlier one, was sent before it went (Zenoh may deliver it after the departure) and
        # counts for nothing, or a token forged after it would be waited for
        self.left_at: dict[str, int] = {}
        self.revoked: set[str] = set()  # robots whose keys a newer roster revoked
        self.step = 0
        self.state = "waiting"
        self.actions: dict[int, dict[str, int]] = {}
        self.terms: dict[int, dict[str, tuple[float, float]]] = {}  # robots' plan terms
        self.replies: dict[str, tuple[int, bytes]] = {}  # robot -> its latest (step, reply)
        self.history: list[StepRecord] = []
        self.rejected = Rejections(bus, log)
        self.t0 = time.monotonic()
        self.expected = set(self.robots)  # who must be present before the mission (re)starts
        if resume:
            if ledger is None:
                raise ValueError("resuming needs the mission's ledger")
            self._resume(ledger)
            if self.step == 0:  # else `_where_from` left the last closed step's regions
                self._note_regions()
        elif ledger is not None:
            ledger.set_meta(scenario=scenario.name, seed=seed, robots=self.robots,
                            targets=len(self.world.targets), clock=runtime.clock,
                            config=self.config, open_step=0, state="running")

    # ---- restart --------------------------------------------------------------------------------
    def _resume(self, ledger: Ledger) -> None:
        meta = ledger.meta()
        if meta.get("config") != self.config:
            raise ValueError("the ledger belongs to another mission (scenario, seed or clock "
                             "differ)")
        if meta.get("state") == "done":
            raise ValueError("the ledger's mission is already over")
        w = self.world
        self.step = int(meta.get("open_step", 0))
        for c in ledger.confirmations():  # first: what a replayed look lost depends on them
            w.confirmed[c["cell"]] = Confirmation(c["cell"], c["robot"], c["step"])
        rows = ledger.steps()
        self._where_from(rows)
        for row in rows:  # in step order, so each robot ends at its latest pose
            st = w.robots[row["robot"]]
            pose = (row["x"], row["y"])
            self.actions.setdefault(row["step"], {})[row["robot"]] = row["action"]
            if row["mi"] is not None and row["cgf"] is not None:
                self.terms.setdefault(row["step"], {})[row["robot"]] = (row["mi"], row["cgf"])
            # every look again: the mechanism metrics (and perception failures) are noted
            # from the looks, as the world made them
            obs = w.replay_look(row["robot"], row["step"], pose, row["action"], bool(row["ok"]))
            st.pose, st.distance, st.step = pose, row["distance"], row["step"]
            if row["step"] == self.step:  # the reply it may not have received: regenerate it
                res = StepResult(bool(row["ok"]), row["reason"], obs, ())
                self.replies[row["robot"]] = (row["step"], encode(_reply(
                    row["robot"], res, st.distance, self.step)))
        # wait only for the robots still in the mission when the world went down (those that
        # acted in the last closed step or the open one): one that was dead then may never come
        last = set(self.actions.get(self.step - 1, {})) | set(self.actions.get(self.step, {}))
        self.expected = last or set(self.robots)
        for t in [t for t in self.actions if t < self.step - 1]:  # the ledger has them
            self.actions.pop(t)
            self.terms.pop(t, None)
        log.info("resuming mission at step %d: %d/%d targets confirmed", self.step,
                 len(w.confirmed), len(w.targets))
        self.tell("resumed")

    def _where_from(self, rows: list[dict]) -> None:
        """The `where` runs of the closed steps, from the ledger's rows (the pose after the
        step of every robot that acted in it)."""
        if self.regions is None:
            return
        by_step: dict[int, dict[str, Pose2]] = {}
        for row in rows:
            by_step.setdefault(row["step"], {})[row["robot"]] = (row["x"], row["y"])
        for t in range(self.step):
            self.closed_regions = self.regions.of_poses(by_step.get(t, {}))
            self._note_where(t)

    def mission_history(self) -> list[StepRecord]:
        """The closed steps' records (results.json's `history`). With a ledger the world keeps
        none in memory, since over a long mission they add up (the soak: 2,000 steps of eight
        robots): they are read back from the ledger's rows, which hold the same actions, poses
        (after the step) and plan terms as the records made when each step closed."""
        if self.ledger is None:
            return self.history
        closed = self.step if self.state == "done" else self.step - 1
        return ledger_history(self.world, self.ledger.steps(), closed)

    def tell(self, event: Event) -> None:
        """Append a progress event (at `self.step`) to the --events file, if one was named:
        the launcher's way to follow the mission (always after the log line saying the same,
        which people read)."""
        if self.events_file is not None:
            append_event(self.events_file, Progress(
                event=event, step=self.step, steps=self.scenario.mission.steps,
                confirmed=len(self.world.confirmed), targets=len(self.world.targets)))

    # ---- Zenoh threads: only quick work, under the lock ----------------------------------------
    def on_step(self, key: str, payload: bytes | None) -> bytes | None:
        try:
            req = decode_strict(StepRequest, payload)
            if req.robot not in self.robots or key != self.keys.step(req.robot):
                raise ProtocolError("StepRequest", f"robot {req.robot!r} on key {key}")
            self._check_request(req)
        except ProtocolError as e:
            self._reject(e)
            return None
        with self.lock:
            if req.step > self.left_at.get(req.robot, -1):
                self.heard.add(req.robot)
            return self._execute(req)

    def _check_request(self, req: StepRequest) -> None:
        """What the schema cannot know: the mission's length and the robots' primitives."""
        steps, headings = self.scenario.mission.steps, self.scenario.mission.headings
        if req.step > steps:
            raise ProtocolError("StepRequest", f"step {req.step} is not in the mission "
                                               f"(0..{steps})")
        if req.action >= headings:
            raise ProtocolError("StepRequest", f"action {req.action} is not -1 or a heading "
                                               f"0..{headings - 1}")
        if req.step == 0 and req.action != HOLD:
            raise ProtocolError("StepRequest", "step 0 is the look from the start: action "
                                               "must be -1")

    def rejections(self) -> dict[str, int]:
        """Requests rejected here, and by a signing bus underneath (auth:...), per kind."""
        return self.rejected.counts()

    def _execute(self, req: StepRequest) -> bytes:
        last = self.replies.get(req.robot)
        if last is not None and last[0] == req.step:  # a retry: same answer, nothing re-run
            return last[1]
        st = self.world.robots[req.robot]
        if self.state != "running" or req.step != self.step:
            why = "mission over" if self.state == "done" else (
                f"step {req.step} is not open (open: {self.step}, {self.state})")
            return encode(StepReply(robot=req.robot, step=req.step, ok=False, reason=why,
                                    pose=st.pose, distance=st.distance, executed=False,
                                    open_step=self.step, mission_over=self.state == "done"))
        res = (self.world.start(req.robot) if req.step == 0
               else self.world.step(req.robot, req.step, req.action))
        action = req.action if req.step else HOLD
        self.actions.setdefault(req.step, {})[req.robot] = action
        terms = (req.mi, req.cgf) if req.step and req.mi is not None and req.cgf is not None \
            else None
        if terms is not None:
            self.terms.setdefault(req.step, {})[req.robot] = terms
        reply = encode(_reply(req.robot, res, st.distance, self.step))
        self.replies[req.robot] = (req.step, reply)
        if self.ledger is not None:
            o = res.observation
            self.ledger.record_step(req.step, req.robot, action, res.ok, res.reason, o.pose,
                                    st.distance, len(o.scout_cells), int(o.scout_y.sum()),
                                    len(o.task_cells), list(res.new_confirmations), terms)
            for c in res.new_confirmations:
                self.ledger.record_confirmation(
                    self.world.mechanism.credit(c, req.robot, req.step))
        self.events.put(("acted", req.robot))
        return reply

    def _reject(self, e: ProtocolError) -> None:
        self.rejected.add(e)

    def on_join(self, key: str) -> None:
        self.events.put(("join", self.keys.who(key)))

    def on_leave(self, key: str) -> None:
        self.events.put(("leave", self.keys.who(key)))

    def on_revoked(self, identities) -> None:
        for i in identities:
            if i.startswith("robot:"):
                self.events.put(("revoked", i[len("robot:"):]))

    # ---- main thread ---------------------------------------------------------------------------
    def _await_leaving(self, seconds: float) -> bool:
        """Take in robots leaving (and coming back) for up to `seconds`; False at once when
        none is left."""
        end = time.monotonic() + seconds
        while self.alive and (left := end - time.monotonic()) > 0:
            try:
                kind, who = self.events.get(timeout=left)
            except queue.Empty:
                break
            with self.lock:
                if kind == "leave":
                    self.alive.discard(who)
                elif kind == "join" and who in self.robots and who not in self.revoked:
                    self.alive.add(who)
        return bool(self.alive)

    def _beat(self) -> float:
        """Seconds between clock re-publications now (`HEARTBEAT_RUNNING` while a lockstep
        mission runs)."""
        running = self.state == "running" and self.runtime.clock == "lockstep"
        return HEARTBEAT_RUNNING if running else HEARTBEAT

    def publish_clock(self) -> None:
        """The clock, in full (poses, acted, regions) when it announces a step or state, at the
        end and in real time; the lockstep heartbeats in between (while the team gathers, and
        in a step) carry only the step and state (every agent's traffic would otherwise grow
        with the team and with the time it waits): a robot that missed the announcement asks
        (`on_clock_query`)."""
        rt = self.runtime
        with self.lock:
            now = (self.step, self.state)
            full = rt.clock != "lockstep" or self.state == "done" or now != self._announced
            self._announced = now
            clock = self._clock(full)
            status = Status(step=self.step, steps=self.scenario.mission.steps,
                            confirmed=len(self.world.confirmed), targets=len(self.world.targets),
                            alive=sorted(self.alive), acted=sorted(self.actions.get(self.step, {})))
        self.bus.publish(self.keys.clock, encode(clock), reliable=True)
        self.bus.publish(self.keys.status, encode(status), reliable=False)

    def _clock(self, full: bool = True) -> Clock:
        """The clock now; `full`: with every robot's pose, who acted and the regions. Called
        under the lock."""
        rt = self.runtime
        return Clock(step=self.step, state=self.state, clock=rt.clock, period=rt.period,
                     config=self.config,
                     poses={r: st.pose for r, st in self.world.robots.items()} if full else {},
                     acted=sorted(self.actions.get(self.step, {})) if full else [],
                     regions=self.closed_regions if full else {})

    def on_clock_query(self, key: str, payload: bytes | None) -> bytes | None:
        """`world/clock` asked (empty): the full clock, for a robot whose inbox lost the
        announcement of the step now open (a fault, a restart) and heard only a heartbeat."""
        if payload:
            self._reject(ProtocolError("Clock", f"a query of {len(payload)} bytes (a clock "
                                       "request is empty)"))
            return None
        with self.lock:
            return encode(self._clock())

    def _note_regions(self, step: int | None = None) -> None:
        """With a listening radius: where every robot that acted in `step` stands as it
        closes (None: every robot, before any step closed), for the clock (the robots decide
        from it whose plans and readings they take in; a robot that did not act made no
        reading to wait for or pull)."""
        if self.regions is not None:
            acted = self.actions.get(step, {}) if step is not None else self.world.robots
            self.closed_regions = self.regions.of_poses(
                {r: st.pose for r, st in self.world.robots.items() if r in acted})

    def _note_where(self, step: int) -> None:
        """Step `step` closed with the robots that acted in it in `closed_regions`: extend
        the `where` runs (a run of region "" for a robot that did not act: no reading)."""
        for r in self.where.keys() | self.closed_regions.keys():
            g = self.closed_regions.get(r, "")
            runs = self.where.setdefault(r, [])
            if (runs[-1][1] if runs else "") != g:
                runs.append((step, g))
        self.where_upto = step

    def on_where_query(self, key: str, payload: bytes | None) -> bytes | None:
        """`world/where` asked (empty): the `where` runs, for a robot started again with
        `--rejoin` under a listening radius (it heard none of the clocks before)."""
        if payload:
            self._reject(ProtocolError("Where", f"a query of {len(payload)} bytes (a where "
                                       "request is empty)"))
            return None
        with self.lock:
            return encode(Where(config=self.config, upto=self.where_upto,
                                runs={r: list(rs) for r, rs in self.where.items()}))

    def _presence(self, kind: str, who: str) -> None:
        """A robot's key revoked, its liveliness token come or gone. Called under the lock."""
        if kind == "revoked" and who in self.robots and who not in self.revoked:
            # its key is revoked: it drops out as a departed robot does, for good
            self.revoked.add(who)
            self.alive.discard(who)
            self.heard.discard(who)
            self.expected.discard(who)
            log.warning("robot %s revoked: its steps are refused from now on", who)
        elif kind == "join" and who in self.robots and who not in self.revoked:
            self.alive.add(who)
            log.info("robot %s joined", who)
        elif kind == "leave" and who in self.alive:
            self.alive.discard(who)
            self.heard.discard(who)
            self.left_at[who] = self.step
            log.warning("robot %s left", who)

    def _close_step(self) -> None:
        """Every live robot acted in the open step (lockstep) or its period ran out (real time):
        record it, then open the next step or end the mission. Called under the lock."""
        t = self.step
        if t > 0:
            if self.ledger is None:  # else the ledger holds the steps (`mission_history`)
                self.history.append(step_record(self.world, t, self.actions.get(t, {}),
                                                self.terms.get(t)))
            # the step before is over for good: the clock names who acted in the open step
            # (or, at the end, in the last), the ledger holds the rest
            self.actions.pop(t - 1, None)
            self.terms.pop(t - 1, None)
            log.info("step %d/%d done: %d/%d targets confirmed", t, self.scenario.mission.steps,
                     len(self.world.confirmed), len(self.world.targets))
            self.tell("step")
        self._note_regions(t)
        if self.regions is not None:
            self._note_where(t)
        if self.world.ends_early or t >= self.scenario.mission.steps:
            self.state = "done"
        else:
            self.step = t + 1
        if self.ledger is not None:
            self.ledger.set_meta(open_step=self.step, state=self.state)

    def run(self) -> MissionResult:
        keys, rt = self.keys, self.runtime
        self.bus.serve(keys.root + "/world/step/*", self.on_step)
        self.bus.serve(keys.clock, self.on_clock_query)
        if self.regions is not None:
            self.bus.serve(keys.where, self.on_where_query)
        self.bus.watch(keys.alive_all, self.on_join, self.on_leave)
        watch_revoked = getattr(self.bus, "on_revoked", None)  # a signing bus: a newer roster
        if watch_revoked is not None:
            watch_revoked(self.on_revoked)
        numerics.warm_up()  # before the first step's sensing needs it
        self.bus.declare_token(keys.alive("world"))
        log.info("world up: mission %s, %d robots, %d targets, %s clock", keys.root,
                 len(self.robots), len(self.world.targets), rt.clock)
        self.tell("up")
        deadline = time.monotonic() + rt.startup_timeout
        last_beat, step_started = 0.0, time.monotonic()
        all_present_at: float | None = None
        while True:
            now = time.monotonic()
            if now - last_beat >= self._beat():
                self.publish_clock()
                last_beat = now
            try:
                kind, who = self.events.get(timeout=0.02)
            except queue.Empty:
                kind, who = "", ""
            with self.lock:
                self._presence(kind, who)
                if self.state == "waiting":
                    if self.alive >= self.expected:
                        all_present_at = all_present_at or time.monotonic()
                    else:
                        all_present_at = None  # someone left during the grace
                    if all_present_at and time.monotonic() - all_present_at >= START_GRACE:
                        self.state, step_started = "running", time.monotonic()
                        self.heard |= self.alive
                        log.info("all robots present: mission %s", "resumes" if self.step
                                 else "starts")
                        if self.step and self.expected != set(self.robots):
                            log.info("resumed without %s (not in the mission when the world "
                                     "went down)", ", ".join(sorted(set(self.robots)
                                                                  - self.expected)))
                        last_beat = 0.0
                    elif now > deadline:
                        missing = sorted(self.expected - self.alive)
                        raise TimeoutError(f"robots never joined: {', '.join(missing)}")
                    continue
                if self.state == "running":
                    acted = set(self.actions.get(self.step, {}))
                    present = self.alive & self.heard
                    period_over = time.monotonic() - step_started >= rt.period
                    if rt.clock == "lockstep":
                        ready = (bool(present) and acted >= present and time.monotonic()
                                 - step_started >= rt.min_step_seconds)
                    else:
                        ready = period_over or (self.step == 0 and acted >= present)
                    if ready:
                        self._close_step()
                        step_started, last_beat = time.monotonic(), 0.0
                if self.state == "done":
                    break
        for _ in range(5):  # make sure everyone hears it (until every robot has left)
            self.publish_clock()
            if not self._await_leaving(HEARTBEAT / 2):
                break
        rejected = self.rejections()
        if rejected:
            log.warning("rejected messages: %d (%s)", sum(rejected.values()),
                        ", ".join(f"{k} {n}" for k, n in sorted(rejected.items())))
        else:
            log.info("rejected messages: none")
        result = MissionResult.from_world(self.world, self.step, self.mission_history(),
                                          time.monotonic() - self.t0)
        if self.ledger is not None:
            self.ledger.set_meta(mechanism=result.mechanism)
        return result


def ledger_history(world: World, rows: list[dict], upto: int) -> list[StepRecord]:
    """The records of steps 1..`upto` from the ledger's rows (`Ledger.steps`, in step order):
    each robot that acted in a step with its action, its pose after it and its plan terms,
    and the confirmations the world credited in it."""
    by_step: dict[int, list[dict]] = {}
    for row in rows:
        by_step.setdefault(row["step"], []).append(row)
    out = []
    for t in range(1, upto + 1):
        done = by_step.get(t, [])
        rec = step_record(world, t, {r["robot"]: r["action"] for r in done},
                          {r["robot"]: (r["mi"], r["cgf"]) for r in done
                           if r["mi"] is not None and r["cgf"] is not None})
        at = {r["robot"]: (r["x"], r["y"]) for r in done}
        rec.poses = {r: at[r] for r in rec.actions}
        out.append(rec)
    return out


def _reply(robot: str, res: StepResult, distance: float, open_step: int) -> StepReply:
    o = res.observation
    return StepReply(robot=robot, step=o.step, ok=res.ok, reason=res.reason,
                     pose=(float(o.pose[0]), float(o.pose[1])), distance=distance,
                     scout_cells=o.scout_cells.tolist(), scout_y=o.scout_y.tolist(),
                     task_cells=o.task_cells.tolist(), task_hits=o.task_hits.tolist(),
                     new_confirmations=list(res.new_confirmations), open_step=open_step,
                     obstacle_cells=o.obstacle_cells.tolist())

