# Prometheus alerting rules for coolserve: list this file under `rule_files:` in prometheus.yml
# (next to the scrape job of coolserve.yml, whose job name the `up` rule assumes). Each alert
# names what docs/operations.md ("Failures and what the daemon does") says the operator sees.
groups:
  - name: coolserve
    rules:
      - alert: CoolserveDown
        expr: up{job="coolserve"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "coolserve does not answer its scrape on {{ $labels.instance }}"
          description: "The daemon is stopped or hung. At exit it resets GPU clocks and writes the safe cooling setpoints; check that it did (journalctl -u coolserve)."
      - alert: CoolserveSafeMode
        expr: coolserve_safe_mode == 1
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "coolserve runs in safe mode on {{ $labels.instance }}"
          description: "Coldest supply, most airflow, lowest clocks for at least limits.safe_mode_hold_s; the safety decision (/decisions?layer=safety) says why: lost telemetry, a GPU over its hard limit, a failed loop."
      - alert: CoolserveCoolingUnitWriteFailing
        expr: coolserve_cooling_unit_write_failing == 1
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "the cooling unit refuses or does not receive coolserve's setpoints"
          description: "The unit keeps its last accepted setpoints (its BMS timeout falls back on its own defaults); /status cooling_unit_error says why."
      - alert: CoolserveTelemetryErrors
        expr: increase(coolserve_telemetry_errors_total[5m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "coolserve failed to read {{ $labels.source }} telemetry"
          description: "Reads of GPUs or the cooling unit failed during scrapes in the last 5 minutes; failed telemetry in the daemon's own loop puts it into safe mode."
      - alert: CoolserveGpuOverHardLimit
        expr: max by (instance) (coolserve_gpu_temperature_celsius) > 80
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "a GPU is above 80 C (limits.gpu_hard_max_c default) on {{ $labels.instance }}"
          description: "Set the threshold to your limits.gpu_hard_max_c. The daemon enters safe mode on its own (coldest supply, most airflow, lowest clocks); a GPU staying there means the rack needs attention."
      - alert: CoolserveRequestFailures
        # "or ... * 0": no request succeeded yet (no coolserve_requests_total series), so
        # that every request failing still fires
        expr: >
          sum by (instance) (rate(coolserve_request_failures_total[5m]))
          / (sum by (instance) (rate(coolserve_request_failures_total[5m]))
             + (sum by (instance) (rate(coolserve_requests_total[5m]))
                or sum by (instance) (rate(coolserve_request_failures_total[5m])) * 0)) > 0.05
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "over 5 % of proxied requests fail on {{ $labels.instance }}"
          description: "Errors, disconnects or no pool available (a crashed vLLM backend shows here); client errors the pools refuse are counted apart in coolserve_request_rejected_total."
