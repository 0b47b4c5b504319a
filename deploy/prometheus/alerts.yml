# Alerts on what an operator of a fleet acts upon; every expression uses the server's own
# fedvru_* metrics (tests/test_deploy_manifests.py checks the names against a running server).
groups:
  - name: fedvru
    rules:
      - alert: FedvruServerDown
        expr: up{job="fedvru-server"} == 0
        for: 1m
        annotations:
          summary: "the aggregation server's metrics endpoint does not answer"
      - alert: FedvruRoundsFailing
        expr: increase(fedvru_rounds_failed_total[10m]) > 2
        annotations:
          summary: "rounds keep missing their quorum (min_fit_results): too many stragglers or dropouts"
      - alert: FedvruNotEnoughVehicles
        expr: increase(fedvru_availability_timeouts_total[10m]) > 0
        annotations:
          summary: "fewer vehicles than min_available_clients are connected; no round can start"
      - alert: FedvruRequestsRefused
        expr: sum by (reason) (increase(fedvru_requests_rejected_total[10m])) > 10
        annotations:
          summary: "many requests refused for {{ $labels.reason }} (unknown or revoked vehicles, malformed or late updates)"
