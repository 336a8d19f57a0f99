"""The training loop both agents share (:func:`run_training`: episodes, checkpoints, greedy evaluation and
policy selection, resume), several independent learners in one run (:func:`train_learners`), and
the greedy roll-out that flies a policy (:func:`greedy_rollout`).
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import torch

from infra.errors import InputError
from infra.fileio import json_text, write_text_atomic

from .env import UavGridEnv
from .plots import plot_learners, plot_learning_curve
from .run_files import (
    LEARNERS_DIR,
    METRICS_COLUMNS,
    MetricsLog,
    begin_run,
    check_counts,
    check_like,
    config_to_json,
    load_checkpoint,
    load_policy,
    save_policy,
    save_torch,
    write_config,
)


def greedy_rollout(env: UavGridEnv, act, max_steps: int, *, loop_guard: bool = True) -> list[tuple[int, int]]:
    """Cells visited by the greedy policy ``act(obs, mask) -> action`` from the env's start.

    The policy chooses among the moves that leave the cell (:meth:`UavGridEnv.action_masks`).
    With ``loop_guard`` it also chooses among the moves into cells this flight has not visited
    yet while there are any: every move costs time, so no optimal plan enters a cell twice, and
    a greedy policy whose values are off by more than a move's cost between two neighbours
    would otherwise fly between them until ``max_steps`` (the policy's own preference among the
    remaining moves is kept). :func:`evaluate` reports the flight without the guard as well."""
    if hasattr(act, "bind"):  # a policy that plans on the env's map and goal first (planner.vin.VinPolicy)
        act = act.bind(env)
    obs, info = env.reset(seed=0, options={"start": env.start})  # never an exploring start
    path = [info["cell"]]
    visited = {env.graph.index(*info["cell"])}
    for _ in range(max_steps):
        mask = env.action_masks()
        if loop_guard:
            here = env.graph.index(*path[-1])
            fresh = mask & np.array([env.next_cell(here, a) not in visited for a in range(len(mask))])
            mask = fresh if fresh.any() else mask
        obs, _, terminated, _, info = env.step(act(obs, mask))
        path.append(info["cell"])
        visited.add(env.graph.index(*info["cell"]))
        if terminated:
            break
    return path


def optimum_of(env: UavGridEnv) -> tuple[list[tuple[int, int]], float]:
    """The Dijkstra path and its cost [s] on the env's map, start and goal."""
    from .exact import optimal_path

    path = optimal_path(env.graph, env.start, env.goal)
    return path, env.graph.path_cost_s([env.graph.index(*c) for c in path])


def evaluate(env: UavGridEnv, act, max_steps: int, *, optimal_cost: float | None = None) -> dict:
    """Greedy roll-out of ``act`` (with the loop guard of :func:`greedy_rollout`) with the exact
    planners' metrics and ``optimality_gap``; ``without_loop_guard`` says whether the policy
    alone reaches the goal, with its gap and moves. ``optimal_cost``: the Dijkstra optimum's cost
    [s] on this env when the caller has it (else it is computed)."""
    from .metrics import path_metrics

    best = optimum_of(env)[1] if optimal_cost is None else float(optimal_cost)

    def flight(loop_guard: bool):
        path = greedy_rollout(env, act, max_steps, loop_guard=loop_guard)
        metrics = path_metrics(env.graph, path, env.goal)
        metrics["optimal_cost"] = best
        metrics["optimality_gap"] = (metrics["cost"] / best - 1.0) if metrics["reached"] and best > 0 else None
        return path, metrics

    path, metrics = flight(True)
    raw_path, raw = flight(False)
    metrics["loop_guard"] = True
    metrics["without_loop_guard"] = {"reached": raw["reached"], "optimality_gap": raw["optimality_gap"],
                                     "moves": len(raw_path) - 1, "same_path": raw_path == path}
    return {"path": [list(c) for c in path], "metrics": metrics}

#: How the policy a run saves is chosen (``select_policy``): ``best``, the greedy policy flown
#: from the start every ``eval_every`` episodes and at the end that reached the goal with the
#: highest return (of highest return if none reached it; later ones win ties); ``last``, the
#: network as training left it.
SELECT_POLICIES = ("best", "last")


def _flight(episode, value, reached, episodes: int) -> tuple[int, float, bool]:
    """A greedy flight read back from a checkpoint, checked: (episode, return, reached)."""
    if not (isinstance(episode, int) and not isinstance(episode, bool) and 0 <= episode <= episodes):
        raise ValueError(f"flight episode {episode!r}")
    if not (isinstance(value, (int, float)) and np.isfinite(value)) or not isinstance(reached, bool):
        raise ValueError(f"flight return {value!r}")
    return episode, float(value), reached


def greedy_return(env: UavGridEnv, path: list) -> float:
    """The env's (unscaled) return of a flight along ``path`` (cells from its start)."""
    index = np.array([env.graph.index(*c) for c in path], dtype=np.int64)
    return float(np.sum(env.rewards_of(index[:-1], index[1:]))) if len(index) > 1 else 0.0


def _check_checkpoint(state: dict, agent, config) -> None:
    """Refuse (ValueError) a checkpoint whose parts do not have the form of this run's: the
    agent's and the copies' state as a fresh agent's (:func:`planner.run_files.check_like`),
    cells, actions and buffer positions within their ranges, and the run's log, counters and
    flights of their kinds; before any of it is loaded."""
    check_like(agent.state_dict(), state.get("agent"), "agent")
    check_like(agent.vec.state(), state.get("vec"), "vec")
    num_cells, num_actions = agent.vec.env.graph.num_cells, agent.vec.env.action_space.n
    check_counts(state["vec"]["cell"], "vec.cell", num_cells)
    buffer = state["agent"].get("buffer")
    if buffer is not None:
        size = int(next(iter(buffer.values())).shape[0])
        check_counts(state["agent"]["position"], "agent.position", size)
        check_counts(state["agent"]["filled"], "agent.filled", size + 1)
        check_counts(state["agent"]["gradient_steps"], "agent.gradient_steps", 2 ** 62)
        check_counts(buffer["action"], "agent.buffer.action", num_actions)
        if buffer["obs"].dtype == torch.int64:  # cells, not observations
            for key in ("obs", "next_obs"):
                check_counts(buffer[key], f"agent.buffer.{key}", num_cells)
    counters = state.get("counters")
    if not (isinstance(counters, dict) and all(isinstance(counters.get(k), int) and not isinstance(counters.get(k), bool)
                                               and counters[k] >= 0 for k in ("episodes", "env_steps"))
            and isinstance(counters.get("seconds"), (int, float)) and math.isfinite(counters["seconds"])):
        raise ValueError("counters must hold episodes, env_steps (counts) and seconds")
    rows = state.get("metrics")
    if not (isinstance(rows, list) and len(rows) <= counters["episodes"] + 1 and all(
            isinstance(r, dict) and all(isinstance(r.get(k), (int, float)) and math.isfinite(float(r[k]))
                                        for k in METRICS_COLUMNS if k != "avg_sinr_db") for r in rows)):
        raise ValueError("metrics must be one row per finished episode, of numbers")
    flights = state.get("greedy_flights")
    if not (isinstance(flights, list) and all(isinstance(f, (list, tuple)) and len(f) == 3 for f in flights)):
        raise ValueError("greedy_flights must be (episode, return, reached) triples")
    best = state.get("best_policy")
    if best is not None:
        if not isinstance(best, dict):
            raise ValueError("best_policy must be an object or null")
        check_like(agent.policy_network.state_dict(), best.get("state_dict"), "best_policy.state_dict")


def run_training(agent, config, run: Path, *, resume: bool = False, replace: bool = False,
                 progress: bool | None = None) -> dict:
    """Train ``agent`` (an object of :mod:`planner.ac` or :mod:`planner.ddqn`) into ``run``.

    Writes ``config.json``, ``metrics.csv``, ``checkpoint.pt`` every
    ``config.checkpoint_every`` episodes and at the end, ``policy.pt``, ``evaluation.json`` and
    ``learning_curve.png``. A new run needs a new or empty folder, or ``replace`` to remove an
    earlier run in it. With ``resume``, continues from ``checkpoint.pt`` up to
    ``config.episodes`` (the checkpoint must come from the same algorithm and settings); the
    result is the same as an uninterrupted run. The folder is locked while the run writes it.
    Exactly ``config.episodes`` episodes are counted, whatever the copies finish in one step,
    unless the config's ``step_budget`` (mean steps per episode, the actor-critic's) ends the run
    first, at the step of the copies that reaches ``step_budget * episodes`` steps
    (``ended_by`` in the evaluation).

    Policy selection: every ``config.eval_every`` episodes and at the end, the greedy policy is
    flown from the start (as ``plan --method policy`` flies it, loop guard included) and its
    return in the env's reward recorded; with ``select_policy="best"`` policy.pt holds the
    network of the highest such return among the flights that reached the goal (among all if
    none did): the env's own termination and reward, the optimum is never looked at; as an
    evaluation callback keeps its best model. Training is not affected by it.
    ``evaluation.json`` reports the saved policy, the last one (``last_policy``) and every
    greedy flight (``greedy_flights``).
    """
    import time

    from tqdm.auto import tqdm

    from infra.fileio import locked_dir

    run = Path(run)
    if not resume:
        begin_run(run, replace=replace)
    with locked_dir(run, what="run folder"):
        checkpoint_path = run / "checkpoint.pt"
        log = MetricsLog(run / "metrics.csv")
        if resume:
            if not checkpoint_path.is_file():
                raise InputError(f"has no checkpoint.pt: the run stopped before its first checkpoint (every "
                                 f"{config.checkpoint_every} episodes); start it again with --force", source=str(run))
            state = load_checkpoint(checkpoint_path)
            saved = state.get("config")
            if state.get("algo") != agent.name or not isinstance(saved, dict):
                raise InputError(f"checkpoint.pt belongs to a {state.get('algo')!r} run, config.json to "
                                 f"{agent.name!r}; the folder mixes two runs", source=str(run))
            current = {k: v for k, v in json.loads(json_text(config_to_json(config))).items() if k != "episodes"}
            if {k: v for k, v in saved.items() if k != "episodes"} != current:
                raise InputError("checkpoint.pt was written with other settings than config.json says; "
                                 "the folder mixes two runs (start again with --force)", source=str(run))
            try:
                _check_checkpoint(state, agent, config)
                agent.load_state_dict(state["agent"])
                agent.vec.load_state(state["vec"])
                log.rows = list(state["metrics"])
                counters = dict(state["counters"])
                flights = [_flight(*f, counters["episodes"]) for f in state["greedy_flights"]]
                best = dict(state["best_policy"]) if state["best_policy"] is not None else None
                if best is not None:  # one of the flights, and a network that fits this run's
                    copy.deepcopy(agent.policy_network).load_state_dict(best["state_dict"])
                    best["episode"], best["return"], best["reached"] = _flight(
                        best["episode"], best["return"], best["reached"], counters["episodes"])
                    if (best["episode"], best["return"], best["reached"]) not in flights:
                        raise ValueError("the best policy is none of the flights")
            except (KeyError, TypeError, RuntimeError, ValueError) as exc:
                raise InputError(f"checkpoint.pt does not fit this run ({' '.join(str(exc).split())[:200] or type(exc).__name__})",
                                 source=str(run)) from None
            if counters.get("episodes", 0) > config.episodes:
                raise InputError(f"the run already has {counters['episodes']} episodes, more than the "
                                 f"{config.episodes} asked for", key="--episodes")
        else:
            counters = {"episodes": 0, "env_steps": 0, "seconds": 0.0}
            flights, best = [], None  # (episode, return, reached) of each greedy flight; the best one's network
        write_config(run, agent.name, config)
        saved_config = json.loads(json_text(config_to_json(config)))
        env = agent.vec.env
        # the copies step their own tables (VectorGrid): the env itself is free for the greedy flights
        act = agent.greedy_policy()

        def fly_greedy():
            nonlocal best
            path = greedy_rollout(env, act, config.env.max_episode_steps)
            value = greedy_return(env, path)
            reached = path[-1] == env.goal
            flights.append((counters["episodes"], value, reached))
            # a flight that reaches the goal beats one that does not, then the higher return; later ones win ties
            if best is None or (reached, value) >= (best["reached"], best["return"]):
                best = {"episode": counters["episodes"], "return": value, "reached": reached,
                        "state_dict": {k: v.clone() for k, v in agent.policy_network.state_dict().items()}}

        def checkpoint():
            save_torch(checkpoint_path, {"algo": agent.name, "config": saved_config, "agent": agent.state_dict(),
                                         "vec": agent.vec.state(), "metrics": log.rows, "counters": counters,
                                         "greedy_flights": [list(f) for f in flights], "best_policy": best})
            log.write()

        started = time.perf_counter() - counters["seconds"]
        bar = tqdm(total=config.episodes, initial=counters["episodes"], desc=f"training {agent.name}", unit="ep",
                   disable=None if progress is None else not progress)
        next_checkpoint = (counters["episodes"] // config.checkpoint_every + 1) * config.checkpoint_every
        next_flight = (counters["episodes"] // config.eval_every + 1) * config.eval_every
        budget = getattr(config, "step_budget", None) or 0.0  # mean steps per episode; 0: none
        max_env_steps = budget * config.episodes if budget > 0 else float("inf")
        # every step of the copies finishes an episode at least every episode_steps steps, so this
        # loop ends after at most episodes * episode_steps steps
        while counters["episodes"] < config.episodes and counters["env_steps"] < max_env_steps:
            agent.vec.progress = counters["episodes"] / config.episodes
            finished = agent.step(counters["episodes"])
            counters["env_steps"] += agent.vec.num_envs
            for episode in finished[: config.episodes - counters["episodes"]]:
                counters["episodes"] += 1
                log.add({"episode": counters["episodes"], **episode, "env_steps": counters["env_steps"]})
                bar.update(1)
            if counters["episodes"] >= next_flight and counters["episodes"] < config.episodes:
                fly_greedy()
                next_flight = (counters["episodes"] // config.eval_every + 1) * config.eval_every
            if counters["episodes"] >= next_checkpoint and counters["episodes"] < config.episodes:
                counters["seconds"] = time.perf_counter() - started
                checkpoint()
                next_checkpoint += config.checkpoint_every
        bar.close()
        if not flights or flights[-1][0] != counters["episodes"]:
            fly_greedy()  # the last policy
        counters["seconds"] = time.perf_counter() - started
        checkpoint()

        selected = best if config.select_policy == "best" else None
        if selected is not None and selected["episode"] != counters["episodes"]:
            network = copy.deepcopy(agent.policy_network)
            network.load_state_dict(selected["state_dict"])
        else:
            network, selected = agent.policy_network, {"episode": counters["episodes"]}
        save_policy(run, agent.name, config, network, agent.vec.obs_dim, env.action_space.n)
        _, _, saved_act, _ = load_policy(run)
        evaluation = evaluate(env, saved_act, config.env.max_episode_steps)
        last = evaluation if network is agent.policy_network else evaluate(
            env, act, config.env.max_episode_steps, optimal_cost=evaluation["metrics"]["optimal_cost"])
        first_reach = next((row["episode"] for row in log.rows if row["reached"] and row["from_start"]), None)
        lm = last["metrics"]
        evaluation.update({
            "algo": agent.name, "network": getattr(config, "network", None) or "mlp", "seed": config.seed,
            "episodes": counters["episodes"],
            "env_steps": counters["env_steps"], "train_seconds": round(counters["seconds"], 3),
            "first_reach_episode": first_reach, "select_policy": config.select_policy,
            "ended_by": "episodes" if counters["episodes"] >= config.episodes else "step budget",
            "policy_episode": selected["episode"],
            "last_policy": {"episode": counters["episodes"], "reached": lm["reached"],
                            "optimality_gap": lm["optimality_gap"], "cost": lm["cost"],
                            "same_path": last["path"] == evaluation["path"]},
            "greedy_flights": [{"episode": e, "return": r, "reached": bool(hit)} for e, r, hit in flights]})
        write_text_atomic(run / "evaluation.json", json_text(evaluation) + "\n", immediate=True)
        optimum = -evaluation["metrics"]["optimal_cost"] if env.reward_kind == "cost" else None
        plot_learning_curve(log.rows, run / "learning_curve.png", optimum_return=optimum, flights=flights,
                            selected_episode=selected["episode"] if config.select_policy == "best" else None,
                            title=f"{agent.name} on {Path(config.env.channel_map).name}, reward {env.reward_kind}, "
                                  f"seed {config.seed}")
    return evaluation


def learner_seed(seed: int, k: int) -> int:
    """Seed of learner ``k`` of a run seeded ``seed``: the run's own seed for learner 0 (so that a
    run's first learner trains exactly as a run of one learner does), for the others the k-th
    child of numpy's ``SeedSequence(seed)``: streams independent of each other and of the run's."""
    if k == 0:
        return int(seed)
    return int(np.random.SeedSequence(int(seed), spawn_key=(int(k),)).generate_state(1, np.uint32)[0])


def learner_run(run: Path, k: int) -> Path:
    """The run folder of learner ``k`` of the run ``run`` (made by the learner's own training)."""
    return Path(run) / LEARNERS_DIR / str(k)


def _train_learner(algo: str, config, run: str, resume: bool) -> dict:
    """One learner of a run (in a worker): resumed from its checkpoint if asked and it has one,
    else trained from the start into its own folder (which only the run writes)."""
    from importlib import import_module

    module = import_module(f"planner.{algo}")
    if resume and (Path(run) / "checkpoint.pt").is_file():
        return module.train(config, run, resume=True, progress=False)
    return module.train(config, run, replace=True, progress=False)


def _learners_executor(executor, learners: int):
    """The executor the learners run on: ``executor`` if given; the Ray this process is already
    part of (a worker of a batch of trainings: its learners are scheduled with the other tasks,
    on the cores Ray holds); else a pool of local processes, up to one per core and learner
    (starting a Ray for one command's learners would cost about 9 s), or one after the other on
    a single core."""
    from contextlib import nullcontext

    from infra.executor import Executor, available_cpus

    if executor is not None:
        return nullcontext(executor)
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return Executor("ray")  # not shut down afterwards: it did not start this Ray
    cpus = available_cpus()
    return Executor("processes", num_cpus=min(learners, cpus)) if cpus > 1 else Executor("serial")


def learners_return(evaluation: dict) -> tuple[bool, float]:
    """(reached, return) of the flight of a run's saved policy, as the run recorded it among its
    greedy flights (the env's reward: the optimum is not looked at)."""
    for flight in evaluation["greedy_flights"]:
        if flight["episode"] == evaluation["policy_episode"]:
            return bool(flight["reached"]), float(flight["return"])
    raise ValueError(f"the saved policy (episode {evaluation['policy_episode']}) is none of the run's flights")


def _follow_learners(batch, runs: list[Path], episodes: int, progress: bool | None, poll_s: float = 1.0) -> None:
    """A progress bar of the episodes every learner has finished (from their ``metrics.csv``), with
    its ETA, while ``batch`` runs; it ends when every learner has (the serial backend runs them
    later: then there is nothing to follow)."""
    import time

    from tqdm.auto import tqdm

    if batch.finished() is None:
        return
    bar = tqdm(total=episodes * len(runs), desc=f"training {len(runs)} learners", unit="ep",
               disable=None if progress is None else not progress)
    try:
        while batch.finished() < len(runs):  # every learner ends (its episodes are bounded), so does this
            done = 0
            for run in runs:
                try:
                    with open(run / "metrics.csv", "rb") as handle:
                        done += max(0, sum(1 for _ in handle) - 1)
                except OSError:
                    pass
            bar.update(max(0, min(done, bar.total) - bar.n))
            time.sleep(poll_s)
        bar.update(bar.total - bar.n)
    finally:
        bar.close()


def train_learners(algo: str, config, run: str | os.PathLike, *, resume: bool = False, replace: bool = False,
                   progress: bool | None = None, executor=None) -> dict:
    """Train ``config.learners`` independent learners of ``algo`` with ``config``, learner k from
    :func:`learner_seed` into ``<run>/learners/<k>``, at the same time on the cores there are;
    the run's ``policy.pt`` is the saved policy of the learner whose flight reached the goal with
    the highest return (the same rule as the policy selection within a learner, across
    learners: the env's reward, never the optimum; the lower k on a tie).

    Writes ``config.json`` (the run's settings, its seed and the number of learners),
    ``policy.pt`` and ``metrics.csv`` (copies of the chosen learner's), ``evaluation.json`` (the chosen learner's
    evaluation with ``learner``, ``learners``: each learner's seed, flight and time, and
    ``train_seconds``, the run's time from the first learner's start to the last one's end) and
    ``learning_curve.png`` (every learner's greedy flights). With ``resume``, each learner
    continues from its checkpoint (one stopped before its first checkpoint starts again); the
    result is that of an uninterrupted run."""
    import time
    from dataclasses import replace as dataclass_replace

    from infra.executor import first_error
    from infra.fileio import locked_dir, read_bytes, write_bytes_atomic

    run = Path(run)
    if not resume:
        begin_run(run, replace=replace)
    with locked_dir(run, what="run folder"):
        if (run / LEARNERS_DIR).is_symlink() or (run / LEARNERS_DIR).exists() and not (run / LEARNERS_DIR).is_dir():
            raise InputError(f"{LEARNERS_DIR} is not a folder this run wrote (a link or a file); remove it",
                             source=str(run))
        write_config(run, algo, config)
        subs = [(algo, dataclass_replace(config, seed=learner_seed(config.seed, k), learners=1),
                 str(learner_run(run, k)), resume) for k in range(config.learners)]
        started = time.perf_counter()
        with _learners_executor(executor, config.learners) as ex:
            batch = ex.submit(_train_learner, subs, desc=f"training {config.learners} learners", progress=False,
                              fresh_process=False)
            try:
                _follow_learners(batch, [Path(sub[2]) for sub in subs], config.episodes, progress)
            except BaseException:  # interrupted or terminated while the learners train: they end too
                batch.abort()
                raise
            results = batch.results()
        error = first_error(results)
        if error is not None:
            raise InputError(f"a learner failed: {error}", source=str(run))
        seconds = time.perf_counter() - started
        evaluations = [r.value for r in results]
        ranks = [learners_return(e) for e in evaluations]
        chosen = max(range(len(evaluations)), key=lambda k: (*ranks[k], -k))
        evaluation = dict(evaluations[chosen])
        for name in ("policy.pt", "metrics.csv"):  # the chosen learner's, where a run of one learner has them
            write_bytes_atomic(run / name, read_bytes(learner_run(run, chosen) / name), immediate=True)
        evaluation.update({
            "seed": config.seed, "learner": chosen, "train_seconds": round(seconds, 3),
            "learners": [{"learner": k, "seed": sub[1].seed, "run": f"{LEARNERS_DIR}/{k}", "reached": ranks[k][0],
                          "return": ranks[k][1], "optimality_gap": e["metrics"]["optimality_gap"],
                          "policy_episode": e["policy_episode"], "episodes": e["episodes"],
                          "env_steps": e["env_steps"], "train_seconds": e["train_seconds"]}
                         for k, (sub, e) in enumerate(zip(subs, evaluations))]})
        write_text_atomic(run / "evaluation.json", json_text(evaluation) + "\n", immediate=True)
        optimal = evaluation["metrics"]["optimal_cost"]
        plot_learners(evaluations, chosen, run / "learning_curve.png",
                      optimum_return=-optimal if config.env.reward == "cost" else None,
                      title=f"{algo}: {len(evaluations)} learners on {Path(config.env.channel_map).name}, "
                            f"seed {config.seed}")
    return evaluation
