"""The numbers the planner's options are checked against, and the cost weights: importable
without numpy, so that the command line builds its options (and answers ``--help``) at once.
The planner's modules take them from here."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from infra.errors import InputError, is_finite_number

#: SINR below which a cell counts as an outage [dB]: the lowest modulation and coding scheme of
#: NR's CQI table (TS 38.214 Table 5.2.2.1-2, CQI 1: QPSK at code rate 78/1024, 0.1523 bit/s/Hz;
#: the same as LTE's TS 36.213 Table 7.2.3-1) needs about -6.7 dB for a block error rate of 10 %
#: (link-level mapping of Kawser et al., "Downlink SNR to CQI mapping for different multiple
#: antenna techniques in LTE", IJIEE 2(5), 2012). Below it no data flows at all.
DEFAULT_OUTAGE_THRESHOLD_DB = -6.7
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
#: Smallest grid on which the agents' Q network left to the map is the value-iteration network
#: (:mod:`planner.vin`; ``network``), the perceptron below. The perceptron meets the targets on
#: the layered demo map (2,800 cells) and on LA at every 2nd receiver (1,189 cells); on LA at full
#: resolution (4,617 cells) it flew 611 % above the optimum (README, "Learned planners").
VIN_MIN_CELLS = 3000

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


#: Handover models (:class:`HandoverModel`): ``a3``, as a network hands over (3GPP TS 38.331's
#: event A3 on RSRP), and ``best-sinr``, the station of best SINR in every cell (the paper's).
HANDOVER_KINDS = ("a3", "best-sinr")
HANDOVER_RANGES = {"a3_offset_db": (0.0, 30.0), "time_to_trigger_s": (0.0, 60.0), "ping_pong_s": (0.0, 3600.0)}


@dataclass(frozen=True)
class HandoverModel:
    """Which station serves the UAV along its flight.

    Attributes
    ----------
    kind : str
        ``a3``: the serving station changes when another's received power (RSRP) exceeds the
        serving one's by more than ``a3_offset_db`` (TS 38.331 event A3, offset plus hysteresis)
        for ``time_to_trigger_s``; ``best-sinr``: the station of best SINR in every cell, as in
        the paper (every change of it a handover).
    a3_offset_db : float
        A3 offset and hysteresis together [dB]; 3 dB, a common setting of macro networks.
    time_to_trigger_s : float
        How long the A3 condition must hold [s]; 0.16 s (TS 38.331's ms160), shorter than any
        move of the paper's grid: the condition at the cell entered triggers. Longer times
        count in cells: ceil(time / horizontal move time) consecutive cells.
    ping_pong_s : float
        A handover back to the station served just before, within this many seconds of flight
        after the first, is a ping-pong [s]. 3GPP's mobility studies (TR 36.839) count 1 s of
        time of stay for a ground UE; 10 s (two of the paper's moves) is the shortest window a
        grid of 5 s moves can resolve.
    """

    kind: str = "a3"
    a3_offset_db: float = 3.0
    time_to_trigger_s: float = 0.16
    ping_pong_s: float = 10.0

    def __post_init__(self):
        if self.kind not in HANDOVER_KINDS:
            raise InputError(f"must be one of {', '.join(HANDOVER_KINDS)}, got {self.kind!r}", key="handover")
        for name, (low, high) in HANDOVER_RANGES.items():
            value = getattr(self, name)
            if not (is_finite_number(value) and low <= value <= high):
                raise InputError(f"must be a number from {low:g} to {high:g}, got {value!r}", key=name)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data, *, source: str | None = None) -> HandoverModel:
        if not isinstance(data, dict):
            raise InputError("handover must be an object", source=source)
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r}", source=source, key="handover")
        try:
            return cls(**data)
        except (InputError, TypeError) as exc:
            raise InputError(str(exc), source=source) from None


#: The paper's model: the serving station is the best one of every cell.
BEST_SINR = HandoverModel(kind="best-sinr", a3_offset_db=0.0, time_to_trigger_s=0.0)
