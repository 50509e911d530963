"""F1 per method and prior level from evaluate.py pairs.jsonl files, on the pairs all runs share.

    python benchmarks/subset_f1.py cov=runs/xholo-cov/pairs.jsonl point=runs/xholo-point/pairs.jsonl

Pairs are matched by name; a resized sequence's "@WxH" suffix (evaluate.py --resize) is
ignored, so runs at several resolutions compare on the same frame pairs.
"""
import json, re, sys
runs = {}
for tag, path in (a.split("=") for a in sys.argv[1:]):
    runs[tag] = {re.sub(r"@\d+x\d+", "", json.loads(l)["name"]): json.loads(l) for l in open(path)}
common = set.intersection(*(set(v) for v in runs.values()))
print(f"{len(common)} common pairs")
for tag, rows in runs.items():
    methods = rows[next(iter(common))]["methods"]
    for m, d in methods.items():
        out = []
        for lv in d["levels"]:
            tp = fp = fn = 0
            for n in common:
                c = rows[n]["methods"][m]["levels"][lv]
                tp, fp, fn = tp + c[0], fp + c[1], fn + c[2]
            P = tp / max(tp + fp, 1); R = tp / max(tp + fn, 1); F = 2 * P * R / max(P + R, 1e-9)
            out.append(f"{lv}: {100*F:.1f} ({100*P:.0f}/{100*R:.0f})")
        print(f"[{tag}] {m}: " + "; ".join(out))
