"""Values the paper reports (Ren, Guo, Chen, "Orientation-Preserving Rewards' Balancing in Reinforcement
Learning", IEEE TNNLS 2022), typed in from its tables and text and shown beside ours, labelled as the
paper's. Nothing else in oprl's tables is typed in by hand."""

from __future__ import annotations

# Table I (Sec. VI-B.4): delta of eq. (10) -> (deliveries, charges); and the OP-RL row.
TABLE1_DYNAMIC: dict[float, tuple[int, int]] = {5: (3, 0), 7: (6, 4), 9: (8, 5), 11: (7, 5), 13: (1, 7), 15: (1, 9)}
TABLE1_OPRL: tuple[int, int] = (11, 5)

# Table II: OP-RL's learned weights along its trajectory, at each delivery and charge.
TABLE2: dict[str, list] = {
    "battery": [16, 15, 13, 11, 5, 15, 9, 7, 16, 9, 5, 15, 11, 8, 14, 11],
    "process": [
        "1/0",
        "1/1",
        "2/1",
        "3/1",
        "3/2",
        "4/2",
        "5/2",
        "5/3",
        "6/3",
        "7/3",
        "7/4",
        "8/4",
        "9/4",
        "9/5",
        "10/5",
        "11/5",
    ],
    "w_c": [0.31, 0.78, 0.08, 0.20, 0.98, 0.00, 0.38, 0.94, 0.00, 0.05, 0.92, 0.00, 0.04, 0.86, 0.02, 0.00],
    "w_d": [0.69, 0.22, 0.92, 0.80, 0.02, 1.00, 0.62, 0.06, 1.00, 0.95, 0.08, 1.00, 0.96, 0.14, 0.98, 1.00],
}

# Sec. VI-B.2-3 and Fig. 6 give baselines only in words; their claims, quoted by setting.
BASELINE_CLAIMS: dict[tuple[str, str], str] = {
    ("main", "gamma0.9"): "3 deliveries; myopic (Sec. VI-B.2)",
    ("main", "gamma0.95"): "3 deliveries; myopic (Sec. VI-B.2)",
    ("main", "gamma0.99"): "fails to converge, huge variance (Sec. VI-B.2)",
    ("fixed", "w0.9-0.1"): "about the same as main-only (Sec. VI-B.3)",
    ("fixed", "w0.7-0.3"): "about the same as main-only (Sec. VI-B.3)",
    ("fixed", "w0.5-0.5"): "worse on the main objective (Sec. VI-B.3)",
    ("fixed", "w0.3-0.7"): "biased toward charging (Fig. 7)",
    ("fixed", "w0.1-0.9"): "charges all the time (Fig. 7)",
    ("oprl", "M300-K150"): "10 deliveries (Sec. VI-B.2); 11 in Table I",
}

# Table III (Sec. VI-C.4): Doom, (kills, clips, medkits) per dynamic setting, human players and OP-RL.
# Keys are oprl's setting labels (`SchemeConfig.setting`).
TABLE3: dict[str, tuple[int, int, int]] = {
    "eq11-delta5": (36, 17, 4),
    "eq11-delta8": (24, 13, 4),
    "eq11-delta10": (60, 32, 8),
    "eq11-delta12": (28, 15, 9),
    "eq11-delta20": (6, 5, 10),
    "eq12-M1-delta10": (22, 25, 9),
    "eq12-M3-delta10": (50, 23, 7),
    "eq12-M5-delta10": (52, 20, 10),
}
TABLE3_HUMAN: tuple[int, int, int] = (67, 34, 20)
TABLE3_OPRL: tuple[int, int, int] = (84, 29, 10)

# Sec. VI-C.2-3 and Fig. 8 give the Doom baselines only in words.
DOOM_BASELINE_CLAIMS: dict[tuple[str, str], str] = {
    ("main", "gamma0.9"): "below OP-RL; OP-RL gives a marginal improvement (Sec. VI-C.2, Fig. 8a)",
    ("main", "gamma0.95"): "below OP-RL; OP-RL gives a marginal improvement (Sec. VI-C.2, Fig. 8a)",
    ("main", "gamma0.99"): "below OP-RL; OP-RL gives a marginal improvement (Sec. VI-C.2, Fig. 8a)",
    ("fixed", "w0.6-0.2-0.2"): "only slightly better than main-only; fights, dies (Sec. VI-C.3)",
    ("fixed", "w0.4-0.2-0.4"): "even worse; collects medkits rather than fight (Sec. VI-C.3)",
    ("oprl", "M500-K150"): "84 kills, 29 clips, 10 medkits (Table III)",
    ("oprl-lbfgs", "M500-K150-lbfgs"): "84 kills, 29 clips, 10 medkits (Table III; the paper's fit is not given)",
}
