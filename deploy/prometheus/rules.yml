# Alert rules for qbfd (loaded by prometheus.yml).
#
# Check:      promtool check rules deploy/prometheus/rules.yml
# Unit tests: promtool test rules deploy/prometheus/rules_test.yml
#
# The diagnoser already weighs the evidence over time (a Bayesian filter),
# so a component's ERROR level is the decision itself: the short `for` only
# rides out a single scrape. STALE (no evidence) waits longer, as a robot
# that is switched off is not an emergency.

groups:
  - name: qbfd
    rules:
      - alert: QbfdComponentFailed
        expr: qbfd_component_level{level="ERROR"} == 1
        for: 10s
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.robot }}/{{ $labels.component }} has failed"
          description: >-
            qbfd reads {{ $labels.robot }}/{{ $labels.component }} as ERROR with P(failure)
            {{ with printf `qbfd_component_p_failure{robot="%s",component="%s"}` $labels.robot $labels.component | query }}{{ . | first | value | printf "%.2f" }}{{ end }};
            most probable cause:
            {{ with printf `topk(1, qbfd_component_posterior{robot="%s",component="%s"})` $labels.robot $labels.component | query }}{{ . | first | label "state" }}{{ else }}unknown (no posterior){{ end }}.
            See `qbfd get 'qbfd/{{ $labels.robot }}/{{ $labels.component }}/estimate'`.

      - alert: QbfdComponentStale
        expr: qbfd_component_stale == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.robot }}/{{ $labels.component }} is stale: no fresh evidence"
          description: >-
            The diagnoser has had no observation of {{ $labels.robot }}/{{ $labels.component }}
            for longer than its stale_after, or the robot's agent is gone: nothing is known
            about the component now.

      - alert: QbfdDiagnoserDown
        expr: up{job="qbfd-diagnoser"} == 0 or absent(up{job="qbfd-diagnoser"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "the qbfd diagnoser cannot be scraped"
          description: >-
            No diagnosis is being made or published while the diagnoser is down
            ({{ with $labels.instance }}{{ . }}{{ else }}no target at all{{ end }}).

      - alert: QbfdAgentDown
        expr: up{job="qbfd-agent"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "the qbfd agent on {{ $labels.instance }} cannot be scraped"
          description: >-
            The components of that host are not observed; the diagnoser will read them STALE.

      - alert: QbfdObservationsDropped
        expr: increase(qbfd_queue_dropped_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "the diagnoser drops observations: its queue is full"
          description: >-
            {{ $value | printf "%.0f" }} observations dropped in 5 minutes: the diagnoser
            cannot keep up with what the agents send.
