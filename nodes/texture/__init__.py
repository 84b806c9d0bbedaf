"""The face texture stage (paper §5.1), one concept per module; the node and the stage's public
names are in :mod:`avatarbooth.nodes.texture_builder`."""
