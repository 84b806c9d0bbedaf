"""The operator console (DESIGN.md, "Next"): a small loopback web server (Starlette + uvicorn behind
``avatarbooth.web``'s guard) with one page and a JSON API.

``avatarbooth console`` serves ``static/`` (the page), ``/api/*`` (the running station's captures,
nodes, capture and retake requests; the avatar index) and the avatar folder, reading the
coordinator's status and ``OUT/index.json`` — the same two things a VR room reads.
"""
