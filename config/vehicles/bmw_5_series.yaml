# An executive saloon, understeering. The single-track parameter set "BMW 5" of IPG CarMaker 4.0 as published
# in university vehicle-dynamics course material (TU Munich, "Modellbildung und Simulation in der
# Fahrzeugtechnik"): m 1564 kg, Jz 2230 kg m^2, lv 1.268 m, lh 1.620 m, cornering stiffness 2 x 70,000 N/rad
# per axle; its steering model has a ratio of 13 (steering wheel to road wheel). The steer this package
# measures is the road wheel's, so the ratio here is 1; a car whose steer is read at the steering wheel
# sets steering_ratio: 13.
name: bmw_5_series
description: BMW 5 series (IPG CarMaker 4.0 single-track parameter set)
source: IPG CarMaker 4.0 "BMW 5" single-track parameters, as used in TU Munich course material
mass_kg: 1564
yaw_inertia_kgm2: 2230
lf_m: 1.268
lr_m: 1.620
cornering_stiffness_front_n_per_rad: 140000
cornering_stiffness_rear_n_per_rad: 140000
speed_range_mps: [10, 35]
