# The default car: the two-seat sports car of the paper this package implements (docs/design.md §2).
# Every command and node uses it when no vehicle is named; the shipped models were trained on it.
name: paper_sports_car
description: two-seat sports car of the paper's single-track model
source: the paper's vehicle table (M0, lf, lr, Jz) and its cornering stiffnesses (docs/design.md §2)
mass_kg: 1729
yaw_inertia_kgm2: 2483
lf_m: 1.49
lr_m: 1.16
cornering_stiffness_front_n_per_rad: 142000     # each axle, both tyres, at mu = 1
cornering_stiffness_rear_n_per_rad: 293000
pacejka_shape: 1.3
steering_ratio: 1.0                             # the steer is measured at the road wheel
speed_range_mps: [10, 35]
