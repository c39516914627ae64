"""The closed loop's keep-alive connection: JSON and multipart posts, requests in flight while their answers are
read later, error answers, and a connection the server dropped while idle."""

from __future__ import annotations

import pytest

from clients.sim.connection import ServiceConnection, ServiceError
from tests.stub_service import StubRequest, StubService


def _echo(request: StubRequest) -> tuple[int, object]:
    if request.path.endswith("/refuse"):
        return 422, {"error": {"code": "invalid", "message": "speed: must be finite", "field": "speed"}}
    return 200, {"path": request.path, "content_type": request.content_type, "bytes": len(request.body)}


def test_posts_json_and_multipart_and_parses_the_answer():
    with StubService(_echo) as stub:
        connection = ServiceConnection(stub.url + "/prefix/")
        answer = connection.post_json("/plan", {"state": {"x": 1.5}})
        uploaded = connection.post_form(
            "/riskmap", {"speed": "3.0"}, {"image": ("f.jpg", b"\xff\xd8jpeg", "image/jpeg")}
        )
        connection.close()
    assert answer["path"] == "/prefix/plan" and answer["content_type"] == "application/json"
    assert stub.requests[0].json() == {"state": {"x": 1.5}}
    assert uploaded["content_type"].startswith("multipart/form-data; boundary=")
    form = stub.requests[1].body
    assert b'name="speed"\r\n\r\n3.0' in form and b'filename="f.jpg"' in form and b"\xff\xd8jpeg" in form


def test_an_error_answer_raises_with_its_status_and_the_services_message():
    with StubService(_echo) as stub:
        connection = ServiceConnection(stub.url)
        with pytest.raises(ServiceError, match=r"POST /refuse answered 422: .*speed: must be finite") as raised:
            connection.post_json("/refuse", {})
        connection.close()
    assert raised.value.status == 422


def test_a_connection_dropped_while_idle_is_opened_again():
    with StubService(_echo, drop_idle=True) as stub:
        connection = ServiceConnection(stub.url)
        answers = [connection.post_json(f"/plan/{index}", {}) for index in range(3)]
        connection.close()
    assert [answer["path"] for answer in answers] == ["/plan/0", "/plan/1", "/plan/2"]
    assert len(stub.requests) == 3  # each sent once


def test_requests_on_two_connections_are_in_flight_together_and_answered_when_read():
    with StubService(_echo) as stub:
        maps, plans = ServiceConnection(stub.url), ServiceConnection(stub.url)
        mapping = maps.send_form("/riskmap", {"speed": "3.0"}, {"image": ("f.jpg", b"jpeg", "image/jpeg")})
        planning = plans.send_json("/plan", {"state": {"x": 1.5}})
        planned, mapped = planning.result(), mapping.result()  # read in the other order than sent
        maps.close()
        plans.close()
    assert planned["path"] == "/plan" and mapped["path"] == "/riskmap"
    assert sorted(request.path for request in stub.requests) == ["/plan", "/riskmap"]


def test_a_connection_has_one_request_in_flight_and_each_answer_is_read_once():
    with StubService(_echo) as stub:
        connection = ServiceConnection(stub.url)
        pending = connection.send_json("/plan/0", {})
        with pytest.raises(RuntimeError, match=r"POST /plan/0's answer must be read before another request"):
            connection.send_json("/plan/1", {})
        assert pending.result()["path"] == "/plan/0"
        with pytest.raises(RuntimeError, match="was read or discarded already"):
            pending.result()
        assert connection.post_json("/plan/2", {})["path"] == "/plan/2"  # the connection goes on
        connection.close()
    assert [request.path for request in stub.requests] == ["/plan/0", "/plan/2"]


def test_an_answer_discarded_unread_leaves_the_connection_ready_for_the_next_request():
    with StubService(_echo) as stub:
        connection = ServiceConnection(stub.url)
        pending = connection.send_json("/plan/0", {})
        connection.discard()
        assert connection.post_json("/plan/1", {})["path"] == "/plan/1"
        with pytest.raises(RuntimeError, match="was read or discarded already"):
            pending.result()
        connection.discard()  # nothing unread: nothing to do
        assert connection.post_json("/plan/2", {})["path"] == "/plan/2"
        connection.close()
    # The dropped request went out on a connection of its own, so the stub may record it in any order.
    assert sorted(request.path for request in stub.requests)[-2:] == ["/plan/1", "/plan/2"]


def test_a_url_that_is_not_http_is_refused():
    with pytest.raises(ValueError, match="http"):
        ServiceConnection("ftp://127.0.0.1:21")
