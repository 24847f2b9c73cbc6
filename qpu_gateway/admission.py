"""What a gateway job costs and whether it is admitted: the budgets and the replay memory.

- A job's work is priced per circuit and per shot, circuits x (CIRCUIT_SHOTS + shots) in
  shot-equivalents, so that shots = 1 is not nearly free (the sampled backend's time is all per
  circuit, benchmarks/gateway_pricing.py; a QPU's grows with the shots too); a job above
  `max_job_work` is refused ("over budget") before any circuit is built.
- Queued and running work is capped at `max_pending_work` in all ("busy") and at `client_share`
  of that per client id ("busy" for that client only), so one client cannot starve the others.
- A job asked again is refused ("replay"), so a peer that captured a sealed job cannot spend its
  owner's share with it: a job states when it was sent (`sent_at`, the client's clock, under its
  seal), one sent more than its deadline plus CLOCK_SKEW_S ago (or CLOCK_SKEW_S ahead) is "stale",
  and each client's job ids are remembered until that span has passed, so no replay outlives the
  memory; a client with REMEMBERED_PER_CLIENT jobs in its span gets "busy" (clients on two hosts
  need clocks within CLOCK_SKEW_S, e.g. NTP).

No transport and no lock here: the gateway's core (qpu_gateway/core.py) calls it under its lock.
"""

from __future__ import annotations

from common.wire.messages import QpuJob

CIRCUIT_SHOTS = 1000
"""What one circuit is priced at, in shots. Measured (benchmarks/gateway_pricing.py, an EPYC): the
sampled backend spends ~200 us per circuit of a paper-sized job whatever its shots (1 to 10^6: it
draws the counts of a circuit's outcomes at once); on a QPU every shot is one more run of the
program. 1,000 makes the circuits the larger part of a job's price without making shots free."""
# A paper-sized job (4 heads, 21 nodes, line6, 2 settings, 500 shots: 3,528 circuits) is 5.3e6
# shot-equivalents; 6e7 is about 11 paper jobs, a few minutes of the worker at most.
MAX_JOB_WORK = 60_000_000
REMEMBERED_PER_CLIENT = 65536  # job ids a client may have in its replay span at once (more: "busy")
MAX_CLIENTS = 4096  # client ids with jobs in their replay span at once (without a secret ids are free)
MAX_REMEMBERED = 262_144  # job ids remembered in all (~30 MB), whatever the clients: more are "busy"
CLOCK_SKEW_S = 30.0  # how far a client's clock may be from the gateway's


def job_work(circuits: int, shots: int) -> int:
    """A job's price in shot-equivalents: each circuit CIRCUIT_SHOTS, each shot 1."""
    return circuits * (CIRCUIT_SHOTS + max(shots, 0))


class Admission:
    """The work admitted and not yet answered, in all and per client, and each client's replay memory."""

    def __init__(self, max_job_work: int = MAX_JOB_WORK, max_pending_work: int | None = None,
                 client_share: float = 0.5) -> None:
        self.max_job_work = max_job_work
        self.max_pending_work = max_pending_work if max_pending_work is not None else 4 * max_job_work
        self.client_share = client_share
        self.pending_work = 0
        self.client_work: dict[str, int] = {}
        self._asked: dict[str, dict[str, float]] = {}  # per client: job id -> when a replay of it turns stale
        self._remembered = 0  # job ids in `_asked`, all clients together
        self._purged_at = -float("inf")

    def admit(self, job: QpuJob, circuits: int, now: float) -> tuple[int, str | None, str | None]:
        """(work, refusal, counter): the job's work, counted against the budgets when admitted
        (refusal None); else why not and which counter it counts under (`replays`, `over_budget`,
        `busy`). `now`: the wall clock (the replay span compares it with the client's `sent_at`)."""
        work = job_work(circuits, job.shots)
        refusal = self._replay_refusal(job, now)
        if refusal is not None:
            return work, refusal, "replays"
        if work > self.max_job_work:
            return work, (f"over budget: {work:.3g} shot-equivalents ({circuits} circuits x ({CIRCUIT_SHOTS} + "
                          f"{job.shots} shots)); this gateway takes at most {self.max_job_work:.3g} per job"
                          ), "over_budget"
        if self.pending_work + work > self.max_pending_work:
            return work, "busy: the gateway's queue is full, retry later", "busy"
        if self.client_work.get(job.client, 0) + work > self.client_share * self.max_pending_work:
            return work, f"busy: client {job.client} holds its share of the gateway, retry later", "busy"
        self.pending_work += work
        self.client_work[job.client] = self.client_work.get(job.client, 0) + work
        return work, None, None

    def release(self, client: str, work: int) -> None:
        """An admitted job's work, answered: off the budgets."""
        self.pending_work -= work
        self.client_work[client] = self.client_work.get(client, 0) - work
        if self.client_work[client] <= 0:
            del self.client_work[client]

    def _replay_refusal(self, job: QpuJob, now: float) -> str | None:
        """Why `job` is refused as a replay (stale, asked before, or its client's memory full), or
        None, and then it is remembered whatever comes of it."""
        age = now - job.sent_at
        span = job.deadline_ms / 1000.0 + CLOCK_SKEW_S
        if age > span or age < -CLOCK_SKEW_S:
            return (f"stale: job {job.job_id} of client {job.client} was sent {age:.0f} s ago (a replay, or a "
                    f"clock more than {CLOCK_SKEW_S:.0f} s off); its deadline allows {span:.0f} s")
        full = job.client not in self._asked and len(self._asked) >= MAX_CLIENTS
        if full or self._remembered >= MAX_REMEMBERED:
            self._purge(now)  # forget the ids whose span passed, and the clients left with none
            if job.client not in self._asked and len(self._asked) >= MAX_CLIENTS:
                return f"busy: {len(self._asked)} clients have jobs in their replay span, retry later"
            if self._remembered >= MAX_REMEMBERED:
                return f"busy: the gateway remembers {self._remembered} jobs in their replay span, retry later"
        asked = self._asked.setdefault(job.client, {})
        if job.job_id in asked:
            return f"replay: job {job.job_id} of client {job.client} was asked before"
        while asked and next(iter(asked.values())) < now:  # forgotten once no replay can pass the age check
            del asked[next(iter(asked))]
            self._remembered -= 1
        if len(asked) >= REMEMBERED_PER_CLIENT:
            return f"busy: client {job.client} has {len(asked)} jobs in their replay span, retry later"
        asked[job.job_id] = job.sent_at + span
        self._remembered += 1
        return None

    def _purge(self, now: float) -> None:
        """Every id whose replay span passed forgotten, at most once a second (a full memory under
        a flood would otherwise cost a pass over it per job)."""
        if now - self._purged_at < 1.0:
            return
        self._purged_at = now
        kept = {c: {j: t for j, t in ids.items() if t >= now} for c, ids in self._asked.items()}
        self._asked = {c: ids for c, ids in kept.items() if ids}
        self._remembered = sum(len(ids) for ids in self._asked.values())

    def remembered(self, client: str) -> int:
        """Job ids of `client` in their replay span."""
        return len(self._asked.get(client, {}))
