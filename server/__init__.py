"""The console server: the instrument's REST and WebSocket API over the engine (FastAPI under uvicorn).

Thin over the engine and never in its way: engine commands return at once and run on the server's worker threads,
streams are drained from the engine's bounded topics, images are encoded once on a worker thread and fanned out
to per-client mailboxes that keep only what a client can still use. Who may do what (roles, the control lease,
bearer tokens) is decided here; what the instrument may do is decided by the engine's state machine. Sessions,
scans, events and the audit log persist in SQLite in the data directory, with each scan's result files beside it.
"""
