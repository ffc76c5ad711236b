"""Operator console: the browser page (live FPV, click to guide, status, mini-map) and the
aiohttp server that serves it.  See :class:`ConsoleServer`."""
from services.operator.console.feed import ConsoleFeed, FeedConfig
from services.operator.console.server import ConsoleConfig, ConsoleServer, generate_token, is_loopback

__all__ = ["ConsoleConfig", "ConsoleServer", "ConsoleFeed", "FeedConfig", "generate_token", "is_loopback"]
