# A Prometheus baseline for qbfd's detection benchmark (bench/detection.py):
# what a user might build instead of qbfd from Debian's process-exporter,
# one group per component (label `groupname`), scraped every 1 s, these
# rules evaluated every 1 s. Not part of qbfd's own alerting (rules.yml).
#
# Check:  promtool check rules deploy/prometheus/baseline-rules.yml
#
# What process-exporter gives per group, and why so little of it is used:
#   num_procs                processes of the group: 0 once its process is gone
#   cpu_seconds_total        utime + stime of /proc/<pid>/stat (10 ms ticks), mode user|system
#   context_switches_total   from /proc/<pid>/status: the MAIN thread's only. The
#                            components' main thread waits for signals in a
#                            0.5 s loop, so its voluntary switches go on through
#                            a deadlock and an endless loop alike: they tell
#                            nothing here. Per-thread counters are grouped by
#                            thread name, and every Python thread bears the
#                            process's name, so they do not tell either.
#   states                   threads per state letter (Running, Sleeping, ...)
#   threads_wchan            threads per kernel wait function: a deadlock's
#                            threads wait in a futex, but so do a healthy
#                            component's workers between cycles (barriers)
#   num_threads, memory_bytes, open_filedesc, ...: unchanged by these failures
# The components' messages and console lines, which stop in a deadlock and an
# endless loop, are not visible to process-exporter at all.
#
# The rules are tuned for speed, to be a fair opponent: no `for:` (the rate
# window already asks for the condition over its scrapes), windows as short
# as hold enough scrapes, thresholds well apart from what the benchmark's
# healthy components do (3 % to 22 % of a core in any second, never none).
# A production rule would
# add a `for:` of tens of seconds against restarts and load spikes, and the
# deadlock rule would need a list of the components that are never idle: an
# idle-by-design process reads like a deadlocked one here.
#
# Two sets, told apart by the label `rules`: `rate` (rate() over 3 s: the
# recommended function for alerting, over three scrapes, so that one late or
# missed scrape changes little) is the baseline; `irate` (the last two
# scrapes only: about a second faster, at the price of single-scrape noise)
# is the fastest a user could go with these metrics. The crash rule is the
# same for both.

groups:
  - name: process-failures
    interval: 1s
    rules:
      # A crashed process is gone from /proc (its supervisor reaped it) or is a
      # zombie (not reaped yet): either way it is dead. The group stays on the
      # exporter's page with num_procs 0 once it has been seen.
      - alert: ProcessCrashed
        expr: >-
          namedprocess_namegroup_num_procs == 0
          or max by (groupname) (namedprocess_namegroup_states{state="Zombie"}) > 0
        labels:
          failure: crash
          rules: any
        annotations:
          summary: "{{ $labels.groupname }}: its process is gone"

      # An endless loop keeps a thread on the CPU, with a thread running at the
      # scrape. Half a core, not "near one": a Python loop holds the GIL, so
      # one core at most, and on a busy 2-core machine a spinning thread got
      # 0.6 to 0.7 of one here; the busiest healthy component uses 0.22.
      - alert: ProcessEndlessLoop
        expr: >-
          sum by (groupname) (rate(namedprocess_namegroup_cpu_seconds_total[3s])) > 0.5
          and on (groupname) namedprocess_namegroup_states{state="Running"} > 0
        labels:
          failure: endless_loop
          rules: rate
        annotations:
          summary: "{{ $labels.groupname }}: half a core or more for 3 s"

      # A deadlock stops the process's work: cpu near zero while the process is
      # there. The counter moves by 10 ms ticks, and the threads that still
      # wake (zenoh's, the signal loop) add one now and then: 0.015 lets one
      # tick a second through and stops at two, where the least busy healthy
      # component uses three or more.
      - alert: ProcessDeadlock
        expr: >-
          sum by (groupname) (rate(namedprocess_namegroup_cpu_seconds_total[3s])) < 0.015
          and on (groupname) namedprocess_namegroup_num_procs > 0
        labels:
          failure: deadlock
          rules: rate
        annotations:
          summary: "{{ $labels.groupname }}: no cpu for 3 s while its process is there"

      # The same two over the last two scrapes only.
      - alert: ProcessEndlessLoopIrate
        expr: >-
          sum by (groupname) (irate(namedprocess_namegroup_cpu_seconds_total[3s])) > 0.5
          and on (groupname) namedprocess_namegroup_states{state="Running"} > 0
        labels:
          failure: endless_loop
          rules: irate
        annotations:
          summary: "{{ $labels.groupname }}: half a core or more since the last scrape"

      - alert: ProcessDeadlockIrate
        expr: >-
          sum by (groupname) (irate(namedprocess_namegroup_cpu_seconds_total[3s])) < 0.015
          and on (groupname) namedprocess_namegroup_num_procs > 0
        labels:
          failure: deadlock
          rules: irate
        annotations:
          summary: "{{ $labels.groupname }}: no cpu since the last scrape while its process is there"
