# A heavy SUV with soft tyres for its mass: the parameters of M. Althoff and J. M. Dolan, "Online verification
# of automated road vehicles using reachability analysis", IEEE Transactions on Robotics 30(4), 2014, as the
# Drake toolbox's automotive bicycle model takes them ("representative of a Cadillac SRX"): m 2278 kg,
# lf 1.292 m, lr 1.515 m, Iz 3210 kg m^2, Cf = Cr = 108,000 N/rad.
name: cadillac_srx
description: Cadillac SRX (Althoff and Dolan 2014)
source: Althoff and Dolan, IEEE T-RO 30(4) 2014; Drake automotive BicycleCar defaults
mass_kg: 2278
yaw_inertia_kgm2: 3210
lf_m: 1.292
lr_m: 1.515
cornering_stiffness_front_n_per_rad: 108000
cornering_stiffness_rear_n_per_rad: 108000
speed_range_mps: [10, 35]
