# Prometheus scrape configuration for qbfd.
#
# One diagnoser (central) and one agent per robot host, each started with
# --metrics HOST:PORT (9464 for the diagnoser, 9465 for agents here; any free
# port works). Replace the example targets with yours; keep the job names,
# which the alert rules (rules.yml) and the Grafana dashboard select on.
#
# Check it with:  promtool check config deploy/prometheus/prometheus.yml

global:
  # Estimates move once per diagnoser slice (1 s by default); 5 s keeps a
  # failure visible within seconds without scraping a large fleet too often.
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

# Where alerts go; uncomment and point at your Alertmanager.
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager.example:9093"]

scrape_configs:
  # The diagnosis of every component, robot and the fleet, and the
  # diagnoser's own health. The page grows with the fleet (eleven series per
  # component; 10,000 components take about 0.7 s to serve): for tens of
  # thousands of components scrape every 30 s and raise scrape_timeout.
  - job_name: qbfd-diagnoser
    scrape_timeout: 5s
    static_configs:
      - targets: ["diagnoser.example:9464"]

  # Each host agent: samples, publish failures, sampling interval per component.
  - job_name: qbfd-agent
    static_configs:
      - targets: ["robot1.example:9465", "robot2.example:9465"]
