"""The numbers the planner's options are checked against, and the cost weights: importable
without numpy, so that the command line builds its options (and answers ``--help``) at once.
The planner's modules take them from here."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from maps.errors import InputError, is_finite_number

#: SINR below which a cell counts as an outage [dB]: around -5 dB NR's control channels
#: (PDCCH at its highest aggregation level) stop decoding reliably.
DEFAULT_OUTAGE_THRESHOLD_DB = -5.0
#: Longest roll-out of a policy [moves].
MAX_ROLLOUT_STEPS = 1_000_000
#: Most (start, goal) pairs one comparison may hold (each pair runs Dijkstra four times).
MAX_PAIRS = 100_000
#: Most training episodes of one run.
MAX_EPISODES = 10_000_000
#: Most independent learners one training run may train (the actor-critic's ``learners``).
MAX_LEARNERS = 8
#: Largest grid of one altitude on which the critic left to the map is the online one; above it,
#: the critic from replay (:data:`planner.ac.CRITIC_DEFAULTS`). On LA at every 2nd receiver
#: (41 x 29 = 1,189 cells, 40 moves from A to B) the online critic settles on longer paths (two
#: learners, 10 seeds: median 0.71 %, 4 above 5 %, worst 21.4 %, 3 runs over 2 minutes); the
#: critic from replay with two learners of 16 copies meets the targets there (README, "Learned
#: planners"). The maps measured below it have 315 and 400 cells (the online critic meets the
#: targets there, the critic from replay did not); 800 lies between them and 1,189, not measured itself.
ONLINE_CRITIC_MAX_CELLS = 800

#: Allowed range of every weight: (low, high, whether low itself is excluded). The bounds keep
#: every move cost finite and positive on any grid sinroute can hold, so Dijkstra stays exact.
WEIGHT_RANGES = {
    "speed_mps": (0.01, 1000.0, False),
    "w_handover_s": (0.0, 1e6, False),
    "w_sinr_s_per_db": (0.0, 1e6, False),
    "sinr_target_db": (-100.0, 100.0, False),
    "sinr_floor_db": (-100.0, 100.0, False),
    "climb_mps": (0.01, 1000.0, False),
    "descent_mps": (0.01, 1000.0, False),
}


@dataclass(frozen=True)
class CostWeights:
    """Weights of the move cost; every plan records them, so that anyone can recompute its cost.

    Attributes
    ----------
    speed_mps : float
        UAV ground speed [m/s]; the paper's 10 m/s makes a 50 m move last 5 s.
    w_handover_s : float
        Cost of one handover [s]. 10 s, two 50 m moves: a detour of up to two extra moves
        is worth it to avoid one handover (each costs signalling and, in NR, tens of ms of
        interruption with a risk of failure that grows for aerial users).
    w_sinr_s_per_db : float
        Cost per dB of SINR shortfall below ``sinr_target_db`` in the cell entered [s/dB].
        1 s/dB: crossing a cell 5 dB below target costs as much as one extra move.
    sinr_target_db : float
        SINR above which a cell costs only its flight time [dB]. 0 dB: where NR control
        channels decode with margin and a 400 MHz carrier still gives ~400 Mbit/s.
    sinr_floor_db : float
        SINR counted for cells no station reaches (SINR -inf) [dB], so that the cost stays
        finite and such cells can still be crossed at a price.
    climb_mps, descent_mps : float
        Vertical speeds up and down [m/s]: 5 and 3 m/s, typical limits of multirotors (descent
        slower, to stay out of the vortex ring state); a 15 m layer step takes 3 s up, 5 s down.
    """

    speed_mps: float = 10.0
    w_handover_s: float = 10.0
    w_sinr_s_per_db: float = 1.0
    sinr_target_db: float = 0.0
    sinr_floor_db: float = -20.0
    climb_mps: float = 5.0
    descent_mps: float = 3.0

    def __post_init__(self):
        for name, (low, high, low_open) in WEIGHT_RANGES.items():
            value = getattr(self, name)
            ok = is_finite_number(value) and (value > low if low_open else value >= low) and value <= high
            if not ok:
                relation = ">" if low_open else ">="
                raise InputError(f"must be a number {relation} {low:g} and <= {high:g}, got {value!r}", key=name)

    @classmethod
    def from_dict(cls, data, *, source: str | None = None) -> CostWeights:
        """CostWeights from a plan's or a run's ``cost_weights`` (weights it lacks, such as the
        vertical speeds of plans made before altitude layers, take their defaults); unknown
        keys are errors."""
        if not isinstance(data, dict):
            raise InputError("cost_weights must be an object", source=source)
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r}; allowed: {', '.join(WEIGHT_RANGES)}", source=source,
                             key="cost_weights")
        try:
            return cls(**data)
        except InputError as exc:
            raise InputError(str(exc), source=source) from None

    def to_dict(self) -> dict:
        return asdict(self)
