"""The published API schema against what the routes do: Schemathesis generates requests
from /openapi.json for each role and checks every answer (no 5xx, status codes, content
types and bodies as documented). Bounded: a few examples per operation and role."""

import pytest
import schemathesis
from schemathesis.specs.openapi.checks import positive_data_acceptance
from hypothesis import HealthCheck, given, settings

from app.api.guard import RateLimit
from tests.app.conftest import A, O, V, served_station

pytestmark = pytest.mark.slow

# Operations that take the arms for seconds each (hand-eye, captures) are left to their own tests.
SLOW = ("/api/v1/calibration/arms/{label}", "/api/v1/calibration/capture", "/api/v1/calibration/compute")


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with served_station(tmp_path_factory.mktemp("data"), seed=11) as c:
        c.station.frames.fresh(0.0)  # a frame measured: no 503 "no frame yet"
        c.app.state.hub.publish(c.station.frames.latest)
        # The rate limits have their own tests (test_safety); here they would only make the
        # fuzzer wait out each refusal.
        c.app.state.limits = {name: RateLimit(1000.0, 1000) for name in c.app.state.limits}
        yield c


def test_every_answer_is_documented(client):
    schema = schemathesis.openapi.from_asgi("/openapi.json", client.app)
    failures = []
    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) > 15
    for operation in operations:
        if operation.path in SLOW:
            continue

        @given(case=operation.as_strategy())
        @settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def each(case):
            for headers in (V, O, A):
                # Inputs are checked beyond what a JSON schema says (a beam label against the
                # calibration, an image's bytes): a schema-valid request may rightly be refused.
                case.call_and_validate(headers=headers, excluded_checks=[positive_data_acceptance])

        try:
            each()
        except (Exception, BaseExceptionGroup) as exc:  # every operation's failures, reported together
            failures.append(f"{operation.method.upper()} {operation.path}: {exc}")
    client.station.loop.estop("test")  # whatever the fuzzer did, leave the arms still
    assert not failures, "\n\n".join(failures)
