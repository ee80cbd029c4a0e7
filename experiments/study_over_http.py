"""A simulated participant answering a study over HTTP learns as the same learner does in-process.

The participant is a softmax (Bradley-Terry) person with a known ``w_true`` on Driver. Their
noise is tied to the trajectories (Gumbel noise per query number and trajectory), not to the
side of the screen, so the same person gives the same answers whichever side a trajectory is
shown on; with the same seed the learner then asks the same queries in both runs.

    python experiments/study_over_http.py --queries 40 --batch-size 5

prints one JSON line per batch (alignment of the posterior mean used to choose it, over HTTP
and in-process) and a summary line.
"""

from __future__ import annotations

import argparse
import http.client
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchpref import ActiveLearner, QueryPool, envs
from torchpref.study import Study, StudyConfig, pool_identity


def gumbel_prefers_first(f1, f2, t1, t2, seq, w_true, beta, seed):
    def noise(t):
        g = torch.Generator().manual_seed(seed * 1_000_003 + seq * 1_009 + t)
        return -torch.log(-torch.log(torch.rand((), generator=g, dtype=torch.float64)))

    return beta * float(w_true @ f1.double()) + noise(t1) > beta * float(w_true @ f2.double()) + noise(t2)


def alignment(samples, w_true):
    mean = samples.double().mean(0)
    return float(mean @ w_true / mean.norm())


def request(port, method, path, token, body=None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    conn.request(method, path, body=None if body is None else json.dumps(body), headers=headers)
    reply = conn.getresponse()
    data = json.loads(reply.read())
    conn.close()
    return reply.status, data


def run_over_http(study, token, w_true, beta, seed):
    traj = study.pool.trajectories.features
    clip_to_traj = {clip: t for t, clip in study.store.read("SELECT id, clip FROM trajectories")}
    server = subprocess.Popen(
        [sys.executable, "-m", "torchpref.cli", "study", "serve", str(study.directory), "--port", "0"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        port = int(server.stdout.readline().rsplit(":", 1)[1])
        while True:
            status, body = request(port, "GET", "/api/query", token)
            assert status == 200, body
            if body.get("done"):
                break
            if body.get("preparing"):
                time.sleep(body["retry_after_ms"] / 1000)
                continue
            left = clip_to_traj[body["left"].rsplit("/", 1)[1].removesuffix(".webm")]
            right = clip_to_traj[body["right"].rsplit("/", 1)[1].removesuffix(".webm")]
            first = gumbel_prefers_first(
                traj[left], traj[right], left, right, body["answered"], w_true, beta, seed
            )
            status, ack = request(
                port,
                "POST",
                "/api/answer",
                token,
                {"query": body["query"], "answer": "left" if first else "right"},
            )
            assert status == 200 and ack["stored"], ack
    finally:
        server.terminate()
        server.wait(30)


def checkpoint_alignments(study, pid, w_true):
    """``{answers: alignment}`` of the posterior each stored learner state drew its batch from."""
    from safetensors.torch import load

    rows = study.store.read(
        "SELECT meta, tensors FROM checkpoints WHERE participant = ? ORDER BY batch", (pid,)
    )
    out = {}
    for meta, blob in rows:
        tensors, drawn = load(bytes(blob)), json.loads(meta)["state"]["samples_n"]
        if "posterior.samples" in tensors and drawn >= 0:
            out[drawn] = alignment(tensors["posterior.samples"], w_true)
    return out


def run_in_process(pool, config, w_true, beta, seed):
    traj = pool.trajectories.features
    learner = ActiveLearner(pool, seed=config.participant_seed(1), **config.learner_options())
    asked, aligns = [], {}
    while learner.num_answered < config.queries:
        batch = learner.ask(min(config.batch_size, config.queries - learner.num_answered))
        state = learner.state_dict()
        if "posterior.samples" in state and state["state"]["samples_n"] >= 0:
            aligns[state["state"]["samples_n"]] = alignment(state["posterior.samples"], w_true)
        answers = []
        for i, index in enumerate(batch.indices.tolist()):
            a, b = pool.pairs[index].tolist()
            first = gumbel_prefers_first(traj[a], traj[b], a, b, learner.num_answered + i, w_true, beta, seed)
            answers.append(1 if first else -1)
        asked += batch.indices.tolist()
        learner.tell(batch.ids, answers)
    aligns[learner.num_answered] = alignment(learner.posterior().samples, w_true)
    return asked, aligns


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=40)
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--batch-size", type=int, default=5)
    p.add_argument("--samples", type=int, default=500)
    p.add_argument("--method", default="successive_elimination")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--w-true", default="0.4,-0.6,0.5,0.5")
    p.add_argument("--user-beta", type=float, default=1.0, help="the simulated person's rationality")
    args = p.parse_args(argv)
    w_true = torch.tensor([float(x) for x in args.w_true.split(",")], dtype=torch.float64)
    w_true /= w_true.norm()
    root = Path(tempfile.mkdtemp(prefix="study_http_"))
    pool = QueryPool.build(envs.make("driver"), root / "pool", pairs_from=args.trajectories, seed=args.seed)
    config = StudyConfig(
        task="driver", pool=str(root / "pool"), pool_identity=pool_identity(pool), method=args.method,
        queries=args.queries, batch_size=args.batch_size, samples=args.samples,
        frames=4, fps=5, seed=args.seed,
    )  # fmt: skip
    study, _ = Study.create(root / "study", config, progress=False)
    link = study.add_participant("simulated")
    start = time.perf_counter()
    run_over_http(study, link["token"], w_true, args.user_beta, args.seed)
    http_seconds = time.perf_counter() - start
    http_asked = [q.pool_index for q in study.store.queries(link["participant"])]
    http_align = checkpoint_alignments(study, link["participant"], w_true)
    participant = study.store.participant(link["participant"])
    _, _, meta, tensors = study.store.latest_checkpoint(participant.id)
    final = study.restore_learner(participant, meta, tensors)
    http_align[final.num_answered] = alignment(final.posterior().samples, w_true)
    start = time.perf_counter()
    local_asked, local_align = run_in_process(study.pool, config, w_true, args.user_beta, args.seed)
    local_seconds = time.perf_counter() - start
    for n in sorted(set(http_align) | set(local_align)):
        a, b = http_align.get(n), local_align.get(n)
        row = {"answers": n, "alignment_http": a, "alignment_in_process": b}
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
    n = args.queries
    print(
        json.dumps(
            {
                "same_queries": http_asked == local_asked,
                "queries": args.queries,
                "user_beta": args.user_beta,
                "final_alignment_http": round(http_align[n], 4),
                "final_alignment_in_process": round(local_align[n], 4),
                "http_seconds": round(http_seconds, 1),
                "in_process_seconds": round(local_seconds, 1),
                "threads": torch.get_num_threads(),
            }
        )
    )
    return 0 if http_asked == local_asked else 1


if __name__ == "__main__":
    sys.exit(main())
