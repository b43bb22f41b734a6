"""Schemathesis over the service's OpenAPI: every endpoint, generated input, never a 5xx.

The one 5xx the API promises is 503 on ``POST /v1/sessions`` when every slot is in use
(this server has one slot, so the fuzzer meets it).
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="needs schemathesis (the test extras)")
from hypothesis import HealthCheck, settings

from tests.test_service import Server, serve


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with serve(tmp_path_factory.mktemp("fuzz"), "--max-sessions", "1") as s:
        yield s


def _check(case, url: str) -> int:
    resp = case.call(base_url=url, timeout=120)
    full = (resp.status_code == 503 and case.method == "POST" and case.path == "/v1/sessions"
            and "slots are in use" in resp.json()["error"])
    assert resp.status_code < 500 or full, (case.method, case.formatted_path, resp.status_code,
                                            resp.text[:300])
    if resp.status_code >= 400:
        body = resp.json()
        assert set(body) == {"error", "field"} and isinstance(body["error"], str), body
    return resp.status_code


def test_no_server_error_for_any_input_on_any_endpoint(fuzz_server: Server) -> None:
    import httpx
    from hypothesis import given

    schema = schemathesis.openapi.from_url(fuzz_server.url + "/openapi.json")
    seen: dict[str, set[int]] = {}
    from schemathesis.generation.modes import GenerationMode

    for result in schema.get_all_operations():
        op = result.ok()

        @given(case=op.as_strategy(GenerationMode.POSITIVE) | op.as_strategy(GenerationMode.NEGATIVE))
        @settings(max_examples=16, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        def fuzz(case) -> None:
            code = _check(case, fuzz_server.url)
            seen.setdefault(f"{case.method.upper()} {case.path}", set()).add(code)

        fuzz()
    paths = httpx.get(fuzz_server.url + "/openapi.json").json()["paths"]
    ops = {f"{m.upper()} {p}" for p, item in paths.items() for m in item}
    assert len(ops) >= 10 and ops <= set(seen), sorted(ops - set(seen))
    # bad input was generated and answered with a 4xx, not only happy paths
    assert any(c == 422 for codes in seen.values() for c in codes)
