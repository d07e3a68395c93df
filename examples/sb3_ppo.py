"""Stable-Baselines3 PPO on ``crgnav/ObjectNav-v0``, scored like ``toolkit evaluate``.

    pip install -e ".[sb3]"
    python examples/sb3_ppo.py --dataset datasets/build/smoke.h5 --steps 4096 --out runs/sb3-ppo

1. ``make_vec_env`` of the registered env, each wrapped in :class:`toolkit.wrappers.VectorObservation`
   (1-D vectors: pooled features, the detection and appearance tables, present, target);
2. PPO with ``MultiInputPolicy`` for ``--steps`` environment steps on the train split;
3. the trained model as a policy on the env's observations (:class:`toolkit.external.SB3Policy`,
   what ``toolkit evaluate --agent OUT/ppo.zip --trust-pickle`` plays), on the ``--split`` fixed episodes
   (``--runs`` sampled runs): the same table and ``--json`` file as ``toolkit evaluate``
   (``OUT/evaluate.json``), beside the SB3 model (``OUT/ppo.zip``) and its training log
   (``OUT/progress.csv``; without a logger of its own, SB3 would make an empty folder in the
   system's temporary directory on every ``learn``).

A few thousand steps is a smoke test of the plumbing, not a trained navigator: a memoryless
MLP on pooled features is far from CRG-TSR (``toolkit quickstart`` trains that).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True, help="dataset file with train and --split scenes")
    parser.add_argument("--steps", type=int, default=4096, help="PPO environment steps (default 4096)")
    parser.add_argument("--envs", type=int, default=4, help="environments in SB3's DummyVecEnv")
    parser.add_argument("--split", default="val", help="split scored after training (default val)")
    parser.add_argument("--runs", type=int, default=3, help="sampled evaluation runs")
    parser.add_argument("--greedy", action="store_true", help="evaluate the argmax action (one run)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/sb3-ppo"))
    args = parser.parse_args(argv)

    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure

    import toolkit.env  # noqa: F401  (registers crgnav/ObjectNav-v0)
    from toolkit.evaluate import evaluate_agent, json_payload
    from toolkit.external import SB3Policy
    from toolkit.io import write_json
    from toolkit.metrics import format_table
    from toolkit.offline.dataset import open_dataset
    from toolkit.wrappers import VectorObservation

    # ENV: one dataset in memory, shared by every environment of the DummyVecEnv
    train = open_dataset(args.dataset, splits=("train",))
    envs = make_vec_env("crgnav/ObjectNav-v0", n_envs=args.envs, seed=args.seed, wrapper_class=VectorObservation,
                        env_kwargs={"dataset": train, "split": "train"})
    assert isinstance(envs.observation_space, gymnasium.spaces.Dict)

    # TRAIN
    n_steps = max(16, min(256, args.steps // args.envs))
    model = PPO("MultiInputPolicy", envs, n_steps=n_steps, batch_size=min(64, n_steps * args.envs),
                seed=args.seed, device="cpu", verbose=0)
    args.out.mkdir(parents=True, exist_ok=True)
    model.set_logger(configure(str(args.out), ["csv"]))
    model.learn(total_timesteps=args.steps)
    model.save(args.out / "ppo.zip")

    # EVALUATE: the split's fixed episodes, as toolkit evaluate plays them
    held_out = open_dataset(args.dataset, splits=(args.split,))
    result = evaluate_agent(held_out, args.split, SB3Policy(model, name="sb3-ppo"), runs=args.runs, seed=args.seed,
                            acting="greedy" if args.greedy else "sample")
    runs = result["runs"]
    print(format_table(result, title=f"SB3 PPO ({args.steps} steps) on {args.dataset} [{args.split}], {runs} run(s)"))
    payload = json_payload(result, agent=str(args.out / "ppo.zip"), dataset_path=args.dataset, dataset=held_out,
                           split=args.split, seed=args.seed)
    write_json(args.out / "evaluate.json", payload)
    print(f"wrote {args.out / 'evaluate.json'} and {args.out / 'ppo.zip'}")
    return payload


if __name__ == "__main__":
    main()
