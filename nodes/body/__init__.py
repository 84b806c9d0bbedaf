"""The body stage (paper §5.3.1), one concept per module; the node and the stage's public names
are in :mod:`avatarbooth.nodes.body_fitter`."""
