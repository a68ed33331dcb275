"""Policies over the network: the wire codecs, the protocol's message layouts, the websocket
server that wraps any ``Policy``, and the clients.

- ``msgpack_numpy``: openpi's codec (msgpack maps, arrays as ``__ndarray__`` maps, no pickle).
- ``protocol``: what travels: the metadata frame, both observation forms (openpi's LIBERO keys and
  the project's own batch of raw frames with episode seed and step), the reply and its checks.
- ``client``: a blocking websocket client with a connect deadline (the runner's side).
- ``server``: the asyncio websocket server that batches concurrent requests into one policy call.

The runner's side of a served policy is ``libero_ivra.policies.remote``: still a ``Policy``.
"""
