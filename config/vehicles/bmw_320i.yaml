# A compact saloon. Figures of the CommonRoad benchmark's vehicle 2 (M. Althoff, M. Koschi, S. Manzinger,
# "CommonRoad: Composable benchmarks for motion planning on roads", IEEE Intelligent Vehicles Symposium 2017,
# pp. 719-726; its "vehicle models" document, parameters_vehicle2). CommonRoad gives the single-track
# model's cornering stiffness per unit axle load, C_S = 20.89 1/rad on both axles; the axle stiffnesses here
# are C_S times the static axle loads m g lr / L and m g lf / L (g = 9.81 m/s^2): a neutral-steer car.
name: bmw_320i
description: BMW 320i (CommonRoad vehicle 2)
source: CommonRoad vehicle models, parameters_vehicle2 (Althoff, Koschi, Manzinger, IEEE IV 2017)
mass_kg: 1093
yaw_inertia_kgm2: 1791
lf_m: 1.156
lr_m: 1.422
cornering_stiffness_front_n_per_rad: 123550     # 20.89 1/rad x 5914 N
cornering_stiffness_rear_n_per_rad: 100439      # 20.89 1/rad x 4808 N
speed_range_mps: [10, 35]
