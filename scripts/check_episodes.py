#!/usr/bin/env python3
"""Checks that a run's episodes end as a reference's did: same success, steps and failed stage
for every (policy, task, variant, seed) of the reference.

usage: scripts/check_episodes.py REFERENCE.csv RUN/eval/episodes.jsonl [--policies P,...]
       scripts/check_episodes.py --write REFERENCE.csv RUN/eval/episodes.jsonl

Only the rows of the policies named by --policies must match (default: the scripted expert and
the no-op bound, which depend on the simulator, the tasks and the eval loop alone); the trained
policies' rows are compared and their differences printed, but they also depend on the
machine's floating point, so they fail the check only when named. --write makes REFERENCE from
the run instead.
"""

import csv
import json
import sys

FIELDS = ["policy", "task", "variant", "seed", "success", "steps", "failed_stage"]


def journal(path):
    rows = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                r = json.loads(line)
                row = {k: str(r[k] if r[k] is not None else "") for k in FIELDS}
                row["success"] = row["success"].lower()
                rows[tuple(row[k] for k in FIELDS[:4])] = row
    return rows


def main(argv):
    if argv[:1] == ["--write"] and len(argv) == 3:
        rows = journal(argv[2])
        with open(argv[1], "w", newline="") as f:
            w = csv.DictWriter(f, FIELDS, lineterminator="\n")
            w.writeheader()
            for key in sorted(rows):
                w.writerow(rows[key])
        print(f"{argv[1]}: {len(rows)} episodes")
        return 0
    if len(argv) not in (2, 4) or (len(argv) == 4 and argv[2] != "--policies"):
        print(__doc__, file=sys.stderr)
        return 2
    strict = set(argv[3].split(",")) if len(argv) == 4 else {"expert", "noop"}
    with open(argv[0], newline="") as f:
        reference = list(csv.DictReader(f))
    run = journal(argv[1])
    failed, noted = 0, 0
    for want in reference:
        key = tuple(want[k] for k in FIELDS[:4])
        got = run.get(key)
        if got == want:
            continue
        what = "missing" if got is None else ", ".join(
            f"{k} {want[k]} -> {got[k]}" for k in FIELDS[4:] if got[k] != want[k]
        )
        if want["policy"] in strict:
            failed += 1
            print(f"DIFFERS {' '.join(key)}: {what}")
        else:
            noted += 1
            print(f"differs (not checked) {' '.join(key)}: {what}")
    checked = sum(r["policy"] in strict for r in reference)
    print(
        f"{argv[1]} against {argv[0]}: {checked - failed}/{checked} episodes of "
        f"{','.join(sorted(strict))} as before; {noted} other episodes differ"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
