"""Thesis Tables 5.3 / 5.6 / 5.8 (tuned observer parameters per disturbance) and Table 6.2,
transcribed from shared/reference/thesis_tables.yaml (filters stay free of file I/O)."""
from __future__ import annotations

from .params import Range

SCENARIOS = ("kinematic", "identified_small_q", "identified_large_q")
DISTURBANCES = ("gaussian", "outliers", "packet_loss")

SCENARIO_Q = {"kinematic": 1e-6, "identified_small_q": 1e-5, "identified_large_q": 1e-3}
"""Assumed process noise (times I) of each scenario: Table 5.2's Q for the kinematic dataset
(no discrepancy), ||Q||_2 = 1e-5 (5.4) and 1e-3 (5.5) for the identified one."""
SCENARIO_R = 1e-3
SCENARIO_MODEL = {"kinematic": "kinematic", "identified_small_q": "rc_kinematic",
                  "identified_large_q": "rc_kinematic"}

TABLES = {
    "kinematic": {  # Table 5.3
        "gaussian": {"ekf_iw": {"i": 2.0, "nu0": 11.25},
                     "ekf_b": {"alpha0": 9.17, "beta0": 5.89, "i": 4.12},
                     "ekf_b_adp": {"alpha0": 6.6, "beta0": 10.0, "i": 7.03, "nu0": 100.0},
                     "ekf_iw_adp": {"nuQ0": 100.0, "nuR0": 3.0, "i": 10.0}},
        "outliers": {"ekf_iw": {"i": 2.85, "nu0": 6.04},
                     "ekf_b": {"alpha0": 6.98, "beta0": 0.0, "i": 3.95},
                     "ekf_b_adp": {"alpha0": 6.54, "beta0": 10.0, "i": 7.09, "nu0": 100.0},
                     "ekf_iw_adp": {"nuQ0": 100.0, "nuR0": 3.0, "i": 4.79}},
        "packet_loss": {"ekf_iw": {"i": 2.0, "nu0": 100.0},
                        "ekf_b": {"alpha0": 9.17, "beta0": 5.89, "i": 4.12},
                        "ekf_b_adp": {"alpha0": 6.42, "beta0": 10.0, "i": 7.27, "nu0": 100.0},
                        "ekf_iw_adp": {"nuQ0": 100.0, "nuR0": 3.0, "i": 2.0}},
    },
    "identified_small_q": {  # Table 5.6
        "gaussian": {"ekf_iw": {"i": 10.0, "nu0": 100.0},
                     "ekf_b": {"alpha0": 7.16, "beta0": 0.0, "i": 7.1},
                     "ekf_b_adp": {"alpha0": 10.0, "beta0": 4.2, "i": 2.0, "nu0": 3.0},
                     "ekf_iw_adp": {"nuQ0": 8.0, "nuR0": 100.0, "i": 2.0}},
        "outliers": {"ekf_iw": {"i": 10.0, "nu0": 100.0},
                     "ekf_b": {"alpha0": 10.0, "beta0": 0.1, "i": 7.49},
                     "ekf_b_adp": {"alpha0": 6.28, "beta0": 0.1, "i": 2.0, "nu0": 3.0},
                     "ekf_iw_adp": {"nuQ0": 28.49, "nuR0": 3.0, "i": 6.22}},
        "packet_loss": {"ekf_iw": {"i": 10.0, "nu0": 100.0},
                        "ekf_b": {"alpha0": 10.0, "beta0": 0.1, "i": 10.0},
                        "ekf_b_adp": {"alpha0": 10.0, "beta0": 4.18, "i": 2.0, "nu0": 3.0},
                        "ekf_iw_adp": {"nuQ0": 8.0, "nuR0": 20.59, "i": 2.0}},
    },
    "identified_large_q": {  # Table 5.8
        "gaussian": {"ekf_iw": {"i": 2.42, "nu0": 5.73},
                     "ekf_b": {"alpha0": 9.17, "beta0": 5.89, "i": 4.12},
                     "ekf_b_adp": {"alpha0": 0.16, "beta0": 0.4, "i": 7.95, "nu0": 99.93},
                     "ekf_iw_adp": {"nuQ0": 73.93, "nuR0": 5.01, "i": 2.0}},
        "outliers": {"ekf_iw": {"i": 6.96, "nu0": 4.29},
                     "ekf_b": {"alpha0": 0.22, "beta0": 9.11, "i": 5.5},
                     "ekf_b_adp": {"alpha0": 10.0, "beta0": 5.59, "i": 2.0, "nu0": 100.0},
                     "ekf_iw_adp": {"nuQ0": 100.0, "nuR0": 3.0, "i": 4.92}},
        "packet_loss": {"ekf_iw": {"i": 2.0, "nu0": 17.97},
                        "ekf_b": {"alpha0": 9.18, "beta0": 5.93, "i": 4.12},
                        "ekf_b_adp": {"alpha0": 0.8, "beta0": 9.82, "i": 2.33, "nu0": 12.63},
                        "ekf_iw_adp": {"nuQ0": 88.8, "nuR0": 15.41, "i": 2.0}},
    },
}

SEARCH_SPACE = {
    "ekf": {},
    "ekf_iw": {"i": Range(2.0, 10.0), "nu0": Range(3.0, 100.0)},
    "ekf_b": {"alpha0": Range(0.0, 10.0), "beta0": Range(0.0, 10.0), "i": Range(2.0, 10.0)},
    "ekf_b_adp": {"alpha0": Range(0.0, 10.0), "beta0": Range(0.0, 10.0), "i": Range(2.0, 10.0),
                  "nu0": Range(3.0, 100.0)},
    "ekf_iw_adp": {"nuQ0": Range(3.0, 100.0), "nuR0": Range(3.0, 100.0), "i": Range(2.0, 10.0)},
}
"""The hyperparameter box of each thesis filter's Bayesian optimisation (section 5.3.2).

The thesis names the parameters but not the bounds; they are the box its optimiser reported
from: every tuned value in Tables 5.3/5.6/5.8/6.2 lies in it and the values pile up on its
faces (i = 2.0 and 10.0, nu = 3.0 and 100.0, alpha0/beta0 = 0.0 and 10.0). nu >= 3 keeps the
3x3 inverse-Wishart proper. The EKF has no hyperparameters (Q and R belong to the scenario)."""

FRAMEWORK = {  # Table 6.2 (chapter 6 closed loop, prior Q = 1e-3 I)
    "ekf_b": {"alpha0": 1.31, "beta0": 3.92, "i": 8.0},
    "ekf_b_adp": {"alpha0": 10.0, "beta0": 4.83, "nu0": 3.0, "i": 2.0},
    "ekf_iw": {"nu0": 14.9, "i": 10.0},
    "ekf_iw_adp": {"nuQ0": 17.6, "nuR0": 3.0, "i": 10.0},
}

RESULTS = {  # Tables 5.4 / 5.7 / 5.9: [rmse_xy, emax_xy, computation_time_s]
    "kinematic": {
        "gaussian": {"ekf": [0.011636, 0.051601, 0.015476], "ekf_iw": [0.012028, 0.061682, 0.017239],
                     "ekf_b": [0.011636, 0.051601, 0.026903], "ekf_b_adp": [0.015061, 0.054684, 0.046092],
                     "ekf_iw_adp": [0.012973, 0.049840, 0.051654]},
        "outliers": {"ekf": [0.070004, 0.411163, 0.007794], "ekf_iw": [0.016638, 0.176676, 0.011559],
                     "ekf_b": [0.798132, 1.237874, 0.022745], "ekf_b_adp": [0.023556, 0.220525, 0.048677],
                     "ekf_iw_adp": [0.031049, 0.279771, 0.021568]},
        "packet_loss": {"ekf": [0.026828, 0.147029, 0.010883], "ekf_iw": [0.013523, 0.070152, 0.011750],
                        "ekf_b": [0.018422, 0.072054, 0.024483], "ekf_b_adp": [0.021680, 0.219865, 0.041583],
                        "ekf_iw_adp": [0.016045, 0.089382, 0.011250]},
    },
    "identified_small_q": {
        "gaussian": {"ekf": [0.126386, 0.175566, 0.010060], "ekf_iw": [0.147443, 0.204363, 0.050901],
                     "ekf_b": [2.395385, 4.003070, 0.025893], "ekf_b_adp": [0.039059, 0.121088, 0.020694],
                     "ekf_iw_adp": [0.036930, 0.101920, 0.010582]},
        "outliers": {"ekf": [0.160129, 0.648895, 0.010060], "ekf_iw": [0.172320, 0.369092, 0.050901],
                     "ekf_b": [2.815395, 4.623943, 0.025893], "ekf_b_adp": [0.046094, 0.334490, 0.020694],
                     "ekf_iw_adp": [0.079729, 0.593392, 0.010582]},
        "packet_loss": {"ekf": [0.151368, 0.677562, 0.010060], "ekf_iw": [1.028829, 1.787883, 0.050901],
                        "ekf_b": [5.338150, 9.269091, 0.025893], "ekf_b_adp": [0.078110, 0.618666, 0.020694],
                        "ekf_iw_adp": [0.074056, 0.600812, 0.010582]},
    },
    "identified_large_q": {
        "gaussian": {"ekf": [0.039319, 0.111732, 0.007537], "ekf_iw": [0.037166, 0.104784, 0.013029],
                     "ekf_b": [0.039319, 0.111732, 0.029546], "ekf_b_adp": [0.039323, 0.111806, 0.071405],
                     "ekf_iw_adp": [0.037662, 0.106346, 0.011966]},
        "outliers": {"ekf": [0.275430, 2.494505, 0.007537], "ekf_iw": [0.047451, 0.231400, 0.013029],
                     "ekf_b": [0.055910, 0.299032, 0.029546], "ekf_b_adp": [0.051674, 0.503403, 0.071405],
                     "ekf_iw_adp": [0.045599, 0.281840, 0.011966]},
        "packet_loss": {"ekf": [0.086933, 0.876265, 0.007537], "ekf_iw": [0.065877, 0.364489, 0.013029],
                        "ekf_b": [0.628589, 1.835428, 0.029546], "ekf_b_adp": [0.140016, 1.023225, 0.071405],
                        "ekf_iw_adp": [0.066260, 0.385650, 0.011966]},
    },
}
