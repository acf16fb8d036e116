# Unit tests of rules.yml:  promtool test rules deploy/prometheus/rules_test.yml

rule_files:
  - rules.yml

evaluation_interval: 5s

tests:
  # A component read ERROR for longer than 10 s fires, naming the most
  # probable cause; a single ERROR scrape does not.
  - interval: 5s
    input_series:
      - series: 'qbfd_component_level{job="qbfd-diagnoser",robot="r1",component="planner",level="ERROR"}'
        values: '0 0 1 1 1 1 1'
      - series: 'qbfd_component_p_failure{job="qbfd-diagnoser",robot="r1",component="planner"}'
        values: '0.01 0.01 0.93 0.97 0.98 0.98 0.98'
      - series: 'qbfd_component_posterior{job="qbfd-diagnoser",robot="r1",component="planner",state="ok"}'
        values: '0.99 0.99 0.07 0.03 0.02 0.02 0.02'
      - series: 'qbfd_component_posterior{job="qbfd-diagnoser",robot="r1",component="planner",state="deadlock"}'
        values: '0.005 0.005 0.90 0.95 0.96 0.96 0.96'
      - series: 'qbfd_component_posterior{job="qbfd-diagnoser",robot="r1",component="planner",state="crash"}'
        values: '0.005 0.005 0.03 0.02 0.02 0.02 0.02'
      - series: 'qbfd_component_level{job="qbfd-diagnoser",robot="r1",component="camera",level="ERROR"}'
        values: '0 0 1 0 0 0 0'
    alert_rule_test:
      - eval_time: 15s
        alertname: QbfdComponentFailed
        exp_alerts: []
      - eval_time: 25s
        alertname: QbfdComponentFailed
        exp_alerts:
          - exp_labels:
              severity: critical
              job: qbfd-diagnoser
              robot: r1
              component: planner
              level: ERROR
            exp_annotations:
              summary: "r1/planner has failed"
              description: "qbfd reads r1/planner as ERROR with P(failure) 0.98; most probable cause: deadlock. See `qbfd get 'qbfd/r1/planner/estimate'`."

  # A component without fresh evidence for a minute.
  - interval: 15s
    input_series:
      - series: 'qbfd_component_stale{job="qbfd-diagnoser",robot="r2",component="lidar"}'
        values: '0 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 45s
        alertname: QbfdComponentStale
        exp_alerts: []
      - eval_time: 90s
        alertname: QbfdComponentStale
        exp_alerts:
          - exp_labels:
              severity: warning
              job: qbfd-diagnoser
              robot: r2
              component: lidar
            exp_annotations:
              summary: "r2/lidar is stale: no fresh evidence"
              description: "The diagnoser has had no observation of r2/lidar for longer than its stale_after, or the robot's agent is gone: nothing is known about the component now."

  # The diagnoser's target down, and no target at all.
  - interval: 15s
    input_series:
      - series: 'up{job="qbfd-diagnoser",instance="central:9464"}'
        values: '1 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 30s
        alertname: QbfdDiagnoserDown
        exp_alerts: []
      - eval_time: 90s
        alertname: QbfdDiagnoserDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: qbfd-diagnoser
              instance: central:9464
            exp_annotations:
              summary: "the qbfd diagnoser cannot be scraped"
              description: "No diagnosis is being made or published while the diagnoser is down (central:9464)."
  - interval: 15s
    input_series:
      - series: 'up{job="qbfd-agent",instance="robot1:9465"}'
        values: '1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 90s
        alertname: QbfdDiagnoserDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: qbfd-diagnoser
            exp_annotations:
              summary: "the qbfd diagnoser cannot be scraped"
              description: "No diagnosis is being made or published while the diagnoser is down (no target at all)."
      - eval_time: 90s
        alertname: QbfdAgentDown
        exp_alerts: []

  # One agent down among two.
  - interval: 15s
    input_series:
      - series: 'up{job="qbfd-agent",instance="robot1:9465"}'
        values: '1 1 1 1 1 1 1'
      - series: 'up{job="qbfd-agent",instance="robot2:9465"}'
        values: '1 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 30s
        alertname: QbfdAgentDown
        exp_alerts: []
      - eval_time: 90s
        alertname: QbfdAgentDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: qbfd-agent
              instance: robot2:9465
            exp_annotations:
              summary: "the qbfd agent on robot2:9465 cannot be scraped"
              description: "The components of that host are not observed; the diagnoser will read them STALE."

  # Drops of the diagnoser's queue; none while the counter stands still.
  - interval: 1m
    input_series:
      - series: 'qbfd_queue_dropped_total{job="qbfd-diagnoser",instance="central:9464"}'
        values: '0 0 0 0 0 0 0 120 240 240 240 240 240 240 240 240'
    alert_rule_test:
      - eval_time: 5m
        alertname: QbfdObservationsDropped
        exp_alerts: []
      - eval_time: 9m
        alertname: QbfdObservationsDropped
        exp_alerts:
          - exp_labels:
              severity: warning
              job: qbfd-diagnoser
              instance: central:9464
            exp_annotations:
              summary: "the diagnoser drops observations: its queue is full"
              description: "240 observations dropped in 5 minutes: the diagnoser cannot keep up with what the agents send."
