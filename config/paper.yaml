# The paper scenario (yaw_retuner.core.scenario), written by scripts/write_params.py;
# events for a drive of 60 s. Use: ros2 run yaw_retuner <node> --ros-args --params-file THIS_FILE
plant:
  ros__parameters:
    plant: 'paper'
    events: ['20 mu 0.4', '40 mass_delta 200']
controller:
  ros__parameters:
    kp: 0.21068139832343555
    ti: 0.07211679975828303
tuner:
  ros__parameters:
    model: 'e2_wavenet.pt'
    experiment: 'e2'
