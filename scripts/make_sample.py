#!/usr/bin/env python3
"""Extract the small embedded sample (data/sample/) from a VELMA-layout datasets folder.

For each dataset folder it keeps the first --count instances of the split, in file order and
unchanged, and the subgraph of every panorama within --hops links (either direction) of their
routes: nodes.txt and links.txt lines are copied verbatim, in their original order, keeping
only links whose two ends are kept. Python 3 standard library only.

    python3 scripts/make_sample.py --src ../shared/data --out data/sample
"""
import argparse
import collections
import json
import os

# (dataset folder, split, instances kept)
DEFAULT_PLAN = [("map2seq_unseen", "dev", 30), ("touchdown_unseen", "dev", 10)]


def extract(src, out, folder, split, count, hops):
    graph_dir = os.path.join(src, folder, "graph")
    with open(os.path.join(src, folder, "data", split + ".json")) as f:
        lines = [l for l in f if l.strip()][:count]
    instances = [json.loads(l) for l in lines]

    with open(os.path.join(graph_dir, "links.txt")) as f:
        link_lines = [l for l in f if l.strip()]
    adjacency = collections.defaultdict(set)
    for l in link_lines:
        a, _, b = l.strip().split(",")
        adjacency[a].add(b)
        adjacency[b].add(a)

    keep = set()
    frontier = {p for inst in instances for p in inst["route_panoids"]}
    keep |= frontier
    for _ in range(hops):
        frontier = {n for p in frontier for n in adjacency[p]} - keep
        keep |= frontier

    os.makedirs(os.path.join(out, folder, "graph"), exist_ok=True)
    os.makedirs(os.path.join(out, folder, "data"), exist_ok=True)
    with open(os.path.join(graph_dir, "nodes.txt")) as f, \
            open(os.path.join(out, folder, "graph", "nodes.txt"), "w") as g:
        kept_nodes = [l for l in f if l.split(",", 1)[0] in keep]
        g.writelines(kept_nodes)
    with open(os.path.join(out, folder, "graph", "links.txt"), "w") as g:
        kept_links = [l for l in link_lines
                      if l.split(",")[0] in keep and l.strip().split(",")[2] in keep]
        g.writelines(kept_links)
    with open(os.path.join(out, folder, "data", split + ".json"), "w") as g:
        g.writelines(lines)
    print(f"{folder}/{split}: {len(lines)} instances, {len(kept_nodes)} nodes, "
          f"{len(kept_links)} links")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--src", default="../shared/data")
    ap.add_argument("--out", default="data/sample")
    ap.add_argument("--hops", type=int, default=3)
    args = ap.parse_args()
    for folder, split, count in DEFAULT_PLAN:
        extract(args.src, args.out, folder, split, count, args.hops)


if __name__ == "__main__":
    main()
