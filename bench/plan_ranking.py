"""Does the model rank the planner's candidates as the environment does? A diagnostic of a trained run.

From an mbrl run's final model (``RUN_DIR/checkpoints``) it plays MPC episodes on the real env
as the MPC behaviour does (actors/behaviours/mpc.py: plan every k steps, the decoded action of
each planned z_t, h driven by the real observations) and, at ``--states`` of its plan
boundaries, stops to ask the model and the environment the same question. The planner's m
candidates from that state (the run's ``[planner]``: shooting over the sequential or fixed
prior) are rolled out in the model and scored, as a plan scores them; then ``--evaluate`` of
them, the plan's own choice and candidates drawn at random, are **executed** from the same
state: the env restored to the state (``set_state``), each candidate's z_1..z_k in turn,
decoded against h driven by the real observations, exactly as MPC executes a plan. So each
candidate has a predicted k-step return and a real one.

Per state it reports the rank correlation of predicted and real returns over the random
candidates (Spearman), the plan's choice's real return against the candidates' mean (what
choosing bought) and against the best of them (what a planner with the true simulator would
have got from the same candidates), uniform-random actions from the same state, and the gap
|predicted - real| of the choice and of a typical candidate. With ``--contexts`` each state is
asked again from h re-run over only the last C real steps (``planner.context``), since the
model trains on ``mbrl.seq_len``-step windows from a fresh state and a plan from h after a
long episode asks it about states it never trained from.

The model's prediction for one fixed action sequence is also asked ``draws`` times with z_t from
the prior (space = action), so that the spread z alone gives it can be set against the spread
between sequences. ``--train-more N`` probes the same states again after N more learner updates
on the run's own log (the learner resumed in a scratch copy of the run): the model a learner
with more compute would have had on the same data.

    python bench/plan_ranking.py bench/out/mbrl/HalfCheetah-v5-latent-s0 --json out.json
    python bench/plan_ranking.py RUN_DIR --train-more 4000     # also after 4,000 more updates
    python bench/plan_ranking.py RUN_DIR --noise-correlation 0.95   # candidates held over the plan
    python bench/plan_ranking.py RUN_DIR --action-sample            # the decoded actions drawn
    python bench/plan_ranking.py --table a.json b.json         # the README table of saved records
    python bench/plan_ranking.py --table a.json --table-model trained_more   # their --train-more probes

Progress on stderr; the last stdout line is the JSON record.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, now_iso, progress  # noqa: E402


def ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    out = np.empty(len(x))
    out[order] = np.arange(len(x))
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt((ra ** 2).sum() * (rb ** 2).sum())
    return float((ra * rb).sum() / denom) if denom > 0 else 0.0


class Probe:
    """The run's model, planner and env; one real env for the MPC episode, ``evaluate`` for the probes."""

    def __init__(self, run_dir: Path, evaluate: int, seed: int, noise_correlation: float | None = None,
                 action_sample: bool | None = None):
        import gymnasium as gym
        import torch

        from zforce.common.config import RunConfig, from_dict
        from zforce.deploy.rollout import load_model
        from zforce.planner import planner_reward

        self.torch = torch
        self.config = from_dict(RunConfig, json.loads((run_dir / "config.json").read_text()))
        # The run's model asked with candidates drawn otherwise than its planner drew them.
        if noise_correlation is not None:
            self.config.planner = dataclasses.replace(self.config.planner, noise_correlation=noise_correlation)
        if action_sample is not None:
            self.config.planner = dataclasses.replace(self.config.planner, action_sample=action_sample)
        self.model, self.meta = load_model(str(run_dir / "checkpoints"))
        env_id = self.config.env.id
        self.env = gym.make(env_id)
        self.probes = [gym.make(env_id) for _ in range(evaluate)]
        space = self.env.action_space
        self.low, self.high = space.low.astype(np.float32), space.high.astype(np.float32)
        # The reward the run's MPC actors planned with (planner.reward), as they build it.
        goals = getattr(self.env.unwrapped, "goals", None)
        try:
            self.reward = planner_reward(self.config.planner.reward, env_id, goals=goals)
        except ValueError as error:
            raise SystemExit(str(error)) from None
        self.use(self.model)   # the planner, as the run's MPC actors built it
        self.k, self.m, self.T = self.config.planner.execute, self.config.planner.candidates, self.config.planner.horizon
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.seed = seed

    def tensor(self, obs):
        return self.torch.tensor(np.asarray(obs), dtype=self.torch.float32)

    def rerun(self, history, context: int):
        steps = history[-(context + 1):] if context else history
        recurrent = self.model.start(steps[0][0][None])
        for obs, z in steps[1:]:
            recurrent = self.model.observe(recurrent, obs[None], z[None])
        return recurrent

    def facts(self, envs=None) -> dict:
        """What the reward needs of real envs now (planner/rewards.py: env_facts, as the MPC
        behaviour reads it; ``envs`` unwrapped, default the episode's env): their observations
        and, on the wheeled task, their goal index."""
        from zforce.planner import env_facts

        envs = [self.env.unwrapped] if envs is None else envs
        return env_facts(envs, np.stack([env._get_obs() for env in envs]))

    def reward_state(self, facts, rows: int):
        """The reward's state (the wheeled goal index; the shaped reward's Phi too) for ``rows``
        candidates from the real state ``facts``, as a plan starts it; None for stateless rewards."""
        state = self.reward.initial_state(1, **facts)
        return None if state is None else state.repeat_interleave(rows, 0)

    def potential(self, envs) -> np.ndarray:
        """Phi of the probe envs' real states (a shaped reward): the MPC behaviour's real segment
        score adds Phi(end) - Phi(start) to the env's reward, and so does :meth:`execute`."""
        return self.reward.potential(**self.facts([env.unwrapped for env in envs]))

    def start_obs(self, facts, rows: int):
        """The real observation a plan from ``facts`` starts at, for ``rows`` candidates (what a
        model with ``obs_residual`` predicts o_1 from)."""
        return self.tensor(facts["obs"]).reshape(1, -1).repeat(rows, 1)

    def candidates(self, recurrent, facts):
        """The planner's m candidates from (h, c) (1, H): their latents (m, T, Z), predicted
        T-step returns (the plan's score) and k-step returns, and with planner.action_sample
        their actions' noise (m, T, A), else None; the plan's choice is the argmax."""
        torch = self.torch
        h, c = recurrent
        cfg = self.planner.rollout.config
        sampled = self.config.planner.action_sample   # the decoded actions' noise searched beside z's
        eps = self.planner.noise((self.m, self.T, cfg.latent + (cfg.act_dim if sampled else 0)), self.generator)
        noise = eps[..., cfg.latent:].clone() if sampled else None
        result = self.planner.rollout.run((h.repeat(self.m, 1), c.repeat(self.m, 1)), eps[..., : cfg.latent], None,
                                          self.reward, self.reward_state(facts, self.m), self.planner.bounds,
                                          self.start_obs(facts, self.m), noise)
        return (result.latents.clone(), result.actions[:, : self.k].clone(), result.returns.clone().numpy(),
                result.rewards[:, : self.k].clone().numpy(), noise)

    def execute(self, state, recurrent, latents, actions=None, noise=None) -> np.ndarray:
        """Real rewards (E, k) of executing each row of ``latents`` (E, >=k, Z) from the env
        state ``state`` = (qpos, qvel) and recurrent (1, H) as MPC does (each action decoded
        from h driven by the real observations); one probe env per row. With ``actions``
        (E, k, A) those are executed instead, open loop: what the model predicted the rewards of.
        For a shaped planner reward each step's real reward gains Phi(s_j) - Phi(s_{j-1}) of the
        real states, so that real and predicted returns are in the planner's units. ``noise``
        (E, >=k, A): the decoded actions' noise of planner.action_sample, drawn as planned."""
        rows = len(latents)
        envs = self.restore(state, rows)
        phi = self.potential(envs) if self.reward.shaped else None
        h, c = (s.repeat(rows, 1) for s in recurrent)
        real = np.zeros((rows, self.k))
        obs = np.stack([env.unwrapped._get_obs() for env in envs]).astype(np.float32)
        for j in range(self.k):
            z = latents[:, j]
            action = (self.model.imagine((h, c), z=z, last_obs=self.tensor(obs),
                                         action_noise=None if noise is None else noise[:, j]).action
                      if actions is None else actions[:, j]).numpy()
            obs = np.empty((rows, self.env.observation_space.shape[0]), np.float32)
            for i, env in enumerate(self.probes[:rows]):
                obs[i], real[i, j], *_ = env.step(np.clip(action[i], self.low, self.high))
            if phi is not None:
                phi, before = self.potential(envs), phi
                real[:, j] += phi - before
            h, c = self.model.observe((h, c), self.tensor(obs), z)
        return real

    def restore(self, state, rows: int) -> list:
        """The first ``rows`` probe envs, each reset and restored to ``state`` = (qpos, qvel)."""
        qpos, qvel = state
        for env in self.probes[:rows]:
            env.reset(seed=self.seed)
            env.unwrapped.set_state(qpos, qvel)
        return self.probes[:rows]

    def z_spread(self, recurrent, facts, actions, draws: int = 16) -> dict:
        """The model's predicted k-step returns of the action sequences ``actions`` (E, k, A),
        each rolled out ``draws`` times with z_t from the prior (space = action): the std over
        draws (mean over sequences) and the std over sequences of their mean."""
        from zforce.planner.rollout import FusedRollout

        if self._action_rollout is None:
            cfg = self.config.planner
            self._action_rollout = FusedRollout(self.model, cfg.precision, "cpu", "action", cfg.prior,
                                                learned=self.reward.learned, native=cfg.native)
        rows, h, c = len(actions), *recurrent
        planned = actions.repeat_interleave(draws, 0)
        eps = self.planner.noise((rows * draws, self.k, self.planner.rollout.config.latent), self.generator)
        result = self._action_rollout.run((h.repeat(rows * draws, 1), c.repeat(rows * draws, 1)), eps, planned,
                                          self.reward, self.reward_state(facts, rows * draws), self.planner.bounds,
                                          self.start_obs(facts, rows * draws))
        returns = result.rewards.clone().numpy().sum(1).reshape(rows, draws)
        return ({"z_std_of_a_sequence": float(returns.std(1).mean()), "std_over_sequences": float(returns.mean(1).std())},
                returns.mean(1))

    def random_actions(self, state, rows: int) -> np.ndarray:
        """Real k-step returns of uniform-random actions from ``state`` (shaped: with Phi(end) - Phi(start))."""
        envs = self.restore(state, rows)
        real = -self.potential(envs) if self.reward.shaped else np.zeros(rows)
        for i, env in enumerate(envs):
            for _ in range(self.k):
                _, r, *_ = env.step(self.rng.uniform(self.low, self.high))
                real[i] += r
        return real + self.potential(envs) if self.reward.shaped else real

    def ask(self, state, facts, recurrent, evaluate: int) -> dict:
        latents, actions, scores, predicted_steps, noise = self.candidates(recurrent, facts)
        choice = int(scores.argmax())
        others = self.rng.choice(np.delete(np.arange(self.m), choice), evaluate - 1, replace=False)
        index = np.concatenate([[choice], others])
        real_steps = self.execute(state, recurrent, latents[index], noise=None if noise is None else noise[index])
        planned_steps = self.execute(state, recurrent, latents[index], actions[index])
        real, planned, pred = real_steps.sum(1), planned_steps.sum(1), predicted_steps[index].sum(1)
        rand = self.random_actions(state, evaluate)
        spread, averaged = self.z_spread(recurrent, facts, actions[index[1:]])
        return {
            # How far apart the candidates' decoded actions are: their std over the m candidates
            # (mean over the k steps and the action dimensions), in the env's units.
            "candidates_action_std": float(actions.std(0).mean()),
            # The same candidates scored by their actions' predicted return averaged over z draws.
            "spearman_z_averaged": spearman(averaged, real[1:]),
            "spearman_z_averaged_planned_actions": spearman(averaged, planned[1:]),
            # The model's prediction of one action sequence's k-step return varies with z_t (the
            # prior's draws): its std over draws, against the std over candidates of their means.
            # Where the first is larger, a plan's high score is mostly a lucky z, not its actions.
            **spread,
            # Per step j, the rank correlation over the candidates of predicted and real r_j
            # (planned actions open loop): how far ahead the model still tells them apart.
            "step_spearman_planned_actions": [round(spearman(predicted_steps[index[1:], j], planned_steps[1:, j]), 3)
                                              for j in range(self.k)],
            # Per horizon j, the rank correlation of predicted and real returns of the first j steps.
            "horizon_spearman_planned_actions": [
                round(spearman(predicted_steps[index[1:], : j + 1].sum(1), planned_steps[1:, : j + 1].sum(1)), 3)
                for j in range(self.k)],
            "spearman": spearman(pred[1:], real[1:]),
            # The same candidates' planned actions executed open loop: the model's own question.
            "spearman_planned_actions": spearman(pred[1:], planned[1:]),
            "choice_planned_actions_real": float(planned[0]),
            "candidates_planned_actions_real_mean": float(planned[1:].mean()),
            # Per step j = 1..k, mean |predicted r_j - real r_j| of the planned actions open loop.
            "step_error_planned_actions": np.abs(predicted_steps[index] - planned_steps).mean(0).round(3).tolist(),
            "step_predicted_mean": predicted_steps[index].mean(0).round(3).tolist(),
            "step_real_mean": planned_steps.mean(0).round(3).tolist(),
            "choice_real": float(real[0]), "choice_predicted": float(pred[0]),
            "candidates_real_mean": float(real[1:].mean()), "candidates_real_best": float(real[1:].max()),
            "candidates_predicted_mean": float(pred[1:].mean()),
            "random_actions_real_mean": float(rand.mean()),
            "choice_percentile": float((real[1:] < real[0]).mean()),
            "choice_gap": float(abs(pred[0] - real[0])), "candidates_gap_median": float(np.median(np.abs(pred[1:] - real[1:]))),
        }

    def use(self, model) -> None:
        """Plan and predict with ``model`` from here on (the probes' states stay the ones collected)."""
        from zforce.planner import Planner

        self.model = model.eval()
        self.planner = Planner(self.model, self.config.planner, reward=self.reward, action_bounds=(self.low, self.high),
                               model_actions=self.config.mbrl.model_actions)
        self._action_rollout = None

    def collect(self, states: int, every: int) -> list[tuple]:
        """One MPC episode of the current model; at every ``every``-th plan boundary (the first at
        step 0) a snapshot: (t, env state (qpos, qvel), the reward's facts of it, the history of
        (obs, executed z))."""
        obs, _ = self.env.reset(seed=self.seed)
        obs_t = self.tensor(obs)
        recurrent = self.model.start(obs_t[None])
        history = [(obs_t, None)]
        out, plan_index, t = [], 0, 0
        while len(out) < states:
            facts = self.facts()
            if plan_index % every == 0:
                data = self.env.unwrapped.data
                out.append((t, (data.qpos.copy(), data.qvel.copy()), facts, list(history)))
            plan = self.planner.plan(recurrent, reward_state=self.reward.initial_state(1, **facts), generator=self.generator,
                                     obs=obs_t[None])
            for j in range(self.k):
                z = plan.latents[:, j]
                action_noise = None if plan.action_noise is None else plan.action_noise[:, j]
                action = self.model.imagine(recurrent, z=z, last_obs=obs_t[None], action_noise=action_noise).action.numpy()[0]
                obs, _, terminated, truncated, _ = self.env.step(np.clip(action, self.low, self.high))
                obs_t = self.tensor(obs)
                recurrent = self.model.observe(recurrent, obs_t[None], z)
                history.append((obs_t, z[0]))
                t += 1
                if terminated or truncated:
                    return out
            plan_index += 1
        return out

    def probe(self, snapshots: list[tuple], contexts: list[int], evaluate: int) -> list[dict]:
        """The current model asked at each snapshot, from h re-run over the history under it
        (the whole episode, or its last C steps), as an MPC actor's adoption does."""
        out = []
        for t, state, facts, history in snapshots:
            record = {"t": t}
            for context in contexts:
                record[f"context_{context}"] = self.ask(state, facts, self.rerun(history, context), evaluate)
            out.append(record)
            progress(f"t {t}: " + "; ".join(
                f"context {c}: rho {record[f'context_{c}']['spearman']:+.2f}, choice {record[f'context_{c}']['choice_real']:+.2f}"
                f" vs mean {record[f'context_{c}']['candidates_real_mean']:+.2f}, best {record[f'context_{c}']['candidates_real_best']:+.2f}"
                for c in contexts) + f"; random actions {record[f'context_{contexts[0]}']['random_actions_real_mean']:+.2f}")
        return out


def train_more(run_dir: Path, updates: int):
    """The run's learner resumed from its final checkpoint in a scratch copy of the run (its log
    and checkpoints), its replay buffer rebuilt from the log, then ``updates`` more model updates
    as the learner makes them (the run's batch, window and replay weighting): the model a
    learner with more compute would have had on the same data."""
    import shutil
    import tempfile
    import time

    from zforce.common.config import RunConfig, from_dict
    from zforce.learner.mbrl import MBRLMethod
    from zforce.learner.shell import open_method

    config = from_dict(RunConfig, json.loads((run_dir / "config.json").read_text()))
    scratch = Path(tempfile.mkdtemp(prefix="zforce-plan-ranking-"))
    try:
        for path in run_dir.glob("log-*.mcap"):
            shutil.copy(path, scratch)
        shutil.copytree(run_dir / "checkpoints", scratch / "checkpoints")
        method = open_method(MBRLMethod, config, scratch, resume=True)
        start = time.perf_counter()
        for i in range(updates):
            method._model_update()  # the learner's own update (step() would also run PPO and starts)
            if (i + 1) % 500 == 0:
                progress(f"{run_dir.name}: {i + 1} more updates, {time.perf_counter() - start:.0f} s")
        return method.model, method.model_updates
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def summarise(records: list[dict], contexts: list[int]) -> dict:
    out = {}
    for context in contexts:
        rows = [r[f"context_{context}"] for r in records]
        out[f"context_{context}"] = {key: np.mean([row[key] for row in rows], axis=0).round(4).tolist() for key in rows[0]}
    return out


def table(paths: list[str], model: str = "final") -> str:
    """The README's table of saved records (one or several): a row per run, the means over its
    probed states of the ``model`` ("final", or "trained_more" for ``--train-more``)."""
    label = "final model" if model == "final" else "after --train-more"
    out = [f"| run ({label}) | rank correlation, predicted vs real return | same, h from the last 50 steps "
           "| choice's percentile among the candidates (real) | choice, real return | candidates' mean, real "
           "| best of 63 candidates, real | uniform-random actions, real | choice, predicted "
           "| z std of one action sequence / std between sequences | rank correlation of the first j steps' return, j = 1 → k "
           "| candidates' actions, std between them |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for path in paths:
        for run_dir, run in json.loads(Path(path).read_text())["runs"].items():
            if model not in run:
                continue
            mean = run[model]["mean"]
            whole, last = mean["context_0"], mean.get("context_50")
            horizon = whole.get("horizon_spearman_planned_actions")   # absent from records before 2026-12-23
            # How the candidates were drawn, where not as the paper draws them.
            rho = run["planner"].get("noise_correlation", 0.0)
            tags = [f"planner noise held, rho {rho}"] * bool(rho) + ["actions drawn"] * bool(run["planner"].get("action_sample"))
            drawn = f" ({', '.join(tags)})" if tags else ""
            out.append(
                f"| {Path(run_dir).name.split('-', 2)[-1]}{drawn}"
                f" | {whole['spearman']:+.2f} | "
                + ("–" if last is None else f"{last['spearman']:+.2f}")
                + f" | {whole['choice_percentile']:.2f} | {whole['choice_real']:+.2f} | {whole['candidates_real_mean']:+.2f}"
                f" | {whole['candidates_real_best']:+.2f} | {whole['random_actions_real_mean']:+.2f} | {whole['choice_predicted']:+.2f}"
                f" | {whole['z_std_of_a_sequence']:.2f} / {whole['std_over_sequences']:.2f} | "
                + ("–" if not horizon else f"{horizon[0]:+.2f} → {horizon[-1]:+.2f}")
                + (f" | {whole['candidates_action_std']:.2f} |" if "candidates_action_std" in whole else " | – |"))
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--table", nargs="+", default=[], metavar="JSON",
                        help="print the README table of saved records (final models) and exit")
    parser.add_argument("--table-model", choices=["final", "trained_more"], default="final",
                        help="with --table: the final models' probes or those after --train-more")
    parser.add_argument("run_dirs", nargs="*", type=Path, help="mbrl run directories (each has checkpoints/ and config.json)")
    parser.add_argument("--states", type=int, default=8, help="probed states per run")
    parser.add_argument("--every", type=int, default=5, help="probe every this many plans of the MPC episode")
    parser.add_argument("--evaluate", type=int, default=64, help="candidates executed per state (the choice and random ones)")
    parser.add_argument("--contexts", type=int, nargs="+", default=[0, 50],
                        help="h from the whole episode (0) and from the last C real steps")
    parser.add_argument("--train-more", type=int, default=0, metavar="N",
                        help="also probe the run's model after N more learner updates on the run's own logged data")
    parser.add_argument("--noise-correlation", type=float, default=None, metavar="RHO",
                        help="plan with planner.noise_correlation = RHO instead of the run's (held candidates)")
    parser.add_argument("--action-sample", action="store_true",
                        help="plan with planner.action_sample = true (the decoded actions drawn, their noise searched)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the record here")
    args = parser.parse_args()
    if args.table:
        print(table(args.table, args.table_model))
        return
    if not args.run_dirs:
        parser.error("give run directories to probe, or --table JSON...")

    import torch

    torch.set_num_threads(max(1, torch.get_num_threads()))
    runs = {}
    for run_dir in args.run_dirs:
        probe = Probe(run_dir, args.evaluate, args.seed, args.noise_correlation, args.action_sample or None)
        cfg = probe.config.planner
        progress(f"{run_dir}: model v{probe.meta['version']} ({probe.meta['updates']} updates), "
                 f"{cfg.space} {cfg.method} over the {cfg.prior} prior")
        snapshots = probe.collect(args.states, args.every)
        run_model = probe.model
        models = [("final", run_model, probe.meta["updates"])]
        if args.train_more:
            models.append(("trained_more", *train_more(run_dir, args.train_more)))
        out = {"model_version": probe.meta["version"],
               "planner": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "t": [s[0] for s in snapshots]}
        for name, model, updates in models:
            probe.use(model)
            records = probe.probe(snapshots, args.contexts, args.evaluate)
            out[name] = {"updates": updates, "states": records, "mean": summarise(records, args.contexts)}
            progress(f"{run_dir} {name} ({updates} updates): " + json.dumps(
                {c: {k: v for k, v in m.items() if not isinstance(v, list)} for c, m in out[name]["mean"].items()}))
        runs[str(run_dir)] = out
    record = {"bench": "plan_ranking", "date": now_iso(), "machine": machine(), "seed": args.seed,
              "states": args.states, "every": args.every, "evaluate": args.evaluate, "contexts": args.contexts,
              "train_more": args.train_more,
              "runs": runs}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=1) + "\n")
    emit(record)


if __name__ == "__main__":
    main()
