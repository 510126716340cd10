# The car scenario (yaw_retuner.core.scenario), written by scripts/write_params.py;
# events for a drive of 60 s. Use: ros2 run yaw_retuner <node> --ros-args --params-file THIS_FILE
plant:
  ros__parameters:
    actuator_lag: 0.02
    sensor_delay: 1
    tyre: 'pacejka'
    events: ['15 mu 0.4', '30 mass_delta 200', '45 speed 28']
controller:
  ros__parameters:
    kp: 0.24576060277194145
    ti: 0.6909715042679004
tuner:
  ros__parameters:
    model: 'e3_wavenet.pt'
    experiment: 'e3'
