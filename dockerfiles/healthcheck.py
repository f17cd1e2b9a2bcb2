"""The images' HEALTHCHECK: the standard gRPC health check of the `lapla serve` entry point.

    python healthcheck.py [HOST:PORT]     (default 127.0.0.1:$LAPLA_SERVE_PORT, port 6789)

Exit 0 when the server (service "") answers SERVING within LAPLA_HEALTH_TIMEOUT_S seconds
(default 3), 1 otherwise, with the reason on stderr. Needs grpcio and grpcio-health-checking only.
"""

from __future__ import annotations

import os
import sys


def check(target: str, timeout_s: float) -> tuple[bool, str]:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(target) as channel:
        try:
            resp = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=""), timeout=timeout_s
            )
        except grpc.RpcError as e:
            return False, f"{target}: {e.code().name}: {e.details()}"
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    return resp.status == health_pb2.HealthCheckResponse.SERVING, f"{target}: {status}"


def main(argv: list[str]) -> int:
    target = argv[0] if argv else f"127.0.0.1:{os.environ.get('LAPLA_SERVE_PORT', '6789')}"
    ok, message = check(target, float(os.environ.get("LAPLA_HEALTH_TIMEOUT_S", "3")))
    print(message, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
