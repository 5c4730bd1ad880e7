"""`rover-gcs tune`: Bayesian optimisation of filter hyperparameters (docs/TUNING.md).

- `objective`: the scores: mean X-Y RMSE on a chapter-5 benchmark cell (the bench's seeded
  trials), or, on recorded pose logs without ground truth, the censored one-step predictive
  log-likelihood of the measurements (`likelihood`).
- `study`: Optuna storage (SQLite file by default, any RDB URL), resumable studies with
  heartbeats, one worker loop that several processes or machines run on one study.
- `plots`: optimisation history and parameter importances (PNG).
- `report`: the markdown table of tuned against thesis parameters from the JSON outputs.
- `cli`: the command.
"""
