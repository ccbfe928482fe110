"""Copy the rows of one model from a side store into the main one under a new label, where the
model is what the new label's command now trains (session 34: `results/data1k/`'s dense2d
`fsdmp@set-collision_loss10-collision_loss_rollout0.2-width128`, 20k steps on 1,000 contexts, is
dense2d's cpu-profile `fsdmp` since `FSDMPPlanner.profile_env_recipes`). Refuses to add a row
whose (env, setting, method, N, query) the destination already holds.

usage: python adopt.py SRC.csv DST.csv ENV OLD_METHOD NEW_METHOD
"""

import csv
import sys

src, dst, env, old, new = sys.argv[1:6]
with open(dst, newline="") as f:
    reader = csv.DictReader(f)
    fields, rows = reader.fieldnames, list(reader)
key = lambda r: (r["env"], r["setting"], r["method"], r["N"], r["query"])  # noqa: E731
have = {key(r) for r in rows}
with open(src, newline="") as f:
    adopted = [{**r, "method": new} for r in csv.DictReader(f) if r["env"] == env and r["method"] == old]
clash = [key(r) for r in adopted if key(r) in have]
if clash:
    sys.exit(f"{dst} already has {len(clash)} of these rows, e.g. {clash[0]}")
with open(dst, "a", newline="") as f:
    csv.DictWriter(f, fieldnames=fields, lineterminator="\n").writerows([{k: r.get(k, "") for k in fields}
                                                                        for r in adopted])
print(f"{len(adopted)} rows of {env} {old} from {src} added to {dst} as {new}")
