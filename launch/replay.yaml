# The station graph on recordings: the device nodes are players reading capture folders.
#   avatarbooth launch launch/replay.yaml --recordings DIR --out OUT
station:
  name: replay
  out: out
  store: captures
  capture_deadline_s: 120

bus:
  queue_bytes: 268435456       # 256 MB held at most; producers beyond it wait (backpressure)
  heartbeat_s: 1.0
  liveness: 3                  # a replica silent for 3 heartbeats is presumed dead: its work is redelivered
  join_deadline_s: 60
  max_attempts: 3

nodes:
  - name: coordinator
    impl: default
    restart: on-failure
    params:
      store: ${store}
      out: ${out}
      max_in_flight: 8

  - name: dslr_trigger
    impl: player

  - name: depth_grabber
    impl: player

  - name: landmark_detector
    module: avatarbooth.nodes.landmark_detector:LandmarkDetector
    replicas: 2
    params:
      limits: {}               # QA limits (advice only), see nodes/landmark_detector.py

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
      store: ${store}            # to name the subject in the sidecar
      helmet: true
