"""The VR room (paper §6.2): the captured people meet as their avatars in a WebXR page.

``node.py`` the Room node (AvatarReady → the open pages), ``server.py`` the Starlette app (page,
``/api/room``, the WebSocket relay), ``protocol.py`` the pure frame rules (the guards are
avatarbooth.web's), ``idle.py`` the generated idle clip, ``commands.py`` ``avatarbooth room``.
"""
