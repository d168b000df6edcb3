"""The robot-side client of the policy server.

Its own distribution (`pip install packages/controlvla-client`), needing only NumPy (1.x or 2.x),
msgpack and websockets: nothing here imports JAX, TensorFlow or `controlvla_jax`, so it installs on
a robot computer that has just those three. The policy server imports its wire format from here, so
there is one implementation of the protocol.
"""

from controlvla_client.broker import ActionChunkBroker
from controlvla_client.connection import AuthenticationError, PolicyClient, ServerError
from controlvla_client.realtime import AsyncChunkBroker
from controlvla_client.wire import WireError, pack, unpack

__all__ = [
  "ActionChunkBroker",
  "AsyncChunkBroker",
  "AuthenticationError",
  "PolicyClient",
  "ServerError",
  "WireError",
  "pack",
  "unpack",
]
