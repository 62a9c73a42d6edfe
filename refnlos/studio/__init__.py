"""The studio: edit a scene in the browser and watch H and its reconstruction form live.

``refnlos studio [CONFIG]`` serves a local page (:mod:`refnlos.studio.server`); each tab is a
:class:`~refnlos.studio.session.Session` rendering through :mod:`refnlos.api`; every message from
the page is validated by :mod:`refnlos.studio.protocol`. The studio owns no physics.
"""
from .protocol import MessageError, parse_message, scene_from_message, scene_to_message
from .server import StudioServer, create_app, serve
from .session import Session, decode_frame, encode_frame

__all__ = ["MessageError", "parse_message", "scene_from_message", "scene_to_message",
           "StudioServer", "create_app", "serve", "Session", "decode_frame", "encode_frame"]
