"""``anatomap.client``: a typed Python client of the anatomap REST API (jobs and planning
sessions), on httpx. It imports nothing else of anatomap (the server's packages stay
optional on a robot's computer).

A robot loop::

    from anatomap.client import AnatomapClient, reading

    with AnatomapClient("http://127.0.0.1:8000", token="...") as api:
        session = api.create_session("synthetic-0", method="ours", start_vertex=12)
        while not session.done:
            poses = [reading(*probe.sense_at(p, a)) for p, a in
                     zip(session.segment.positions_mm, session.segment.axes)]
            session.observe(poses)
"""

from anatomap.client.api import AnatomapClient, ApiError, Segment, Session, Step, reading

__all__ = ["AnatomapClient", "ApiError", "Segment", "Session", "Step", "reading"]
