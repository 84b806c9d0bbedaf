"""The station's graph in one process, its evaluation against ground truth, and its benchmark.

Commands:

- ``avatarbooth process CAPTURE_DIR --out DIR --json``: the nodes of ``launch/replay.yaml``
  (paper Fig. 2: landmarks §5.1 → face fit §5.2 and texture §5.1 → gender §5.3.2 and body fit
  §5.3.1 → export §4) run in this process on one capture folder, on the in-process transport;
  writes the avatar files and prints per-stage results and timings.
- ``avatarbooth eval captures RECORDINGS --json``: the same graph on each capture folder holding a
  ``truth.json``; absolute errors (height, IPD, face weights, gender, reprojection, landmarks)
  beside DESIGN.md's targets.
- ``avatarbooth bench station RECORDINGS --json``: per-stage timings of the same graph beside the paper's
  Table 1 and our budgets, then latency and throughput through the launched station.

Modules: ``inprocess`` (:class:`~avatarbooth.pipeline.inprocess.Pipeline`: the launch file's nodes
on capture folders), ``evaluate``, ``bench`` (in process), ``station`` (through the launched
station), ``commands`` (the CLI).
"""
