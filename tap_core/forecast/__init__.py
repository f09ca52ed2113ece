"""Failure forecasts: can a policy's own features tell, while it runs, that the rollout is
about to fail, and how early (issue 43)?

One idea per module: `features` (per-step features of stored rollouts: restore, render,
forward; cached per episode and checkpoint), `detectors` (one interface: a learned probe, the
success-only OOD scores, elapsed time as the floor), `conformal` (time-varying alarm
thresholds from held-out successes), `metrics` (SAFE's protocol, lead time, false alarms),
`labels` (each failure's category and onset), `splits` (unseen task, within task),
`protocol` (detectors over the folds), `tables` (the metric table), `trained` (a detector and
its bands as files).
"""
