# The capture station with real devices: two Canon EOS over PTP/USB and a depth sensor.
#   avatarbooth launch launch/station.yaml         then   avatarbooth capture "Ada Lovelace"
station:
  name: station
  out: out
  store: captures
  capture_deadline_s: 120

bus:
  queue_bytes: 268435456
  heartbeat_s: 1.0
  liveness: 3
  join_deadline_s: 60
  max_attempts: 3

nodes:
  - name: coordinator
    impl: default
    params:
      store: ${store}
      out: ${out}
      calibration: station/calibration.json     # the serial check warns when a device differs
      max_in_flight: 8

  - name: dslr_trigger
    impl: ptp                  # player | ptp
    restart: on-failure
    params:
      serials: {c1: "", c2: ""}
      calibration: station/calibration.json
      deadline_s: 10

  - name: depth_grabber
    impl: kinect               # player | realsense | kinect
    restart: on-failure
    params:
      calibration: station/calibration.json

  - name: landmark_detector
    module: avatarbooth.nodes.landmark_detector:LandmarkDetector
    replicas: 2
    params:
      limits: {}

  - name: face_fitter
    module: avatarbooth.nodes.face_fitter:FaceFitter

  - name: texture_builder
    module: avatarbooth.nodes.texture_builder:TextureBuilder

  - name: body_fitter
    module: avatarbooth.nodes.body_fitter:BodyFitter
    params:
      limits: {}

  - name: exporter
    module: avatarbooth.nodes.exporter:Exporter
    params:
      out_dir: ${out}
      helmet: true
