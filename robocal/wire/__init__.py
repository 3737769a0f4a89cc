"""The wire contract (PROTOCOL.md v1): the protocol's pydantic messages and the array codecs.

protocol.py  every message as a pydantic model, the error codes
codecs.py    raw, zstd, png, lz4, rvl array codecs

Imports numpy, msgpack, pydantic and the codec libraries only: the server and every client
(the simulated headset, load tests, a user's own) use it without torch or pybullet.
"""
