# The station graph on recordings: the device nodes are players reading capture folders.
#   avatarbooth launch launch/replay.yaml --recordings DIR --out OUT
station:
  name: replay
  out: out
  store: captures
  capture_deadline_s: 120
  threads_per_node: 1          # OpenCV/BLAS threads per node process: the station parallelises across processes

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
    module: avatarbooth.nodes.landmark_detector.node:LandmarkDetector
    replicas: 2
    params:
      limits: {}               # QA limits (advice only), see nodes/landmark_detector.py
      store: ${store}          # writes STORE/<id>/landmarks_preview.jpg for the console

  - name: face_fitter
    module: avatarbooth.nodes.face_fitter.node:FaceFitter

  - name: texture_builder
    module: avatarbooth.nodes.texture_builder.node:TextureBuilder
    params:
      helmet: &helmet true       # the exporter's setting (below): hair is measured only for a bare head

  - name: body_fitter
    module: avatarbooth.nodes.body_fitter.node:BodyFitter
    params:
      limits: {}                 # QA limits (advice only), see nodes/body_fitter.py
      gender: {method: onnx}     # or fisherfaces (train it with `avatarbooth stage gender-train`)
      # named presets for the rare subject the depth fit cannot serve (paper §7); chosen per
      # capture with `avatarbooth capture --body-preset NAME` (CaptureRequest.overrides)
      body_presets:
        suit_m: {height_m: 1.80, weights: {torso_upper: 0.4, torso_middle: 0.3, torso_lower: 0.2}}
        suit_f: {height_m: 1.65, weights: {torso_lower: 0.4, female: 1.0}}

  - name: exporter
    module: avatarbooth.nodes.exporter.node:Exporter
    params:
      out_dir: ${out}
      store: ${store}            # to name the subject in the sidecar
      helmet: *helmet            # the astronaut helmet (false: the bare head with the photo's hair)
      brows_and_lashes: auto     # the bare head's eyebrows and eyelashes: the photo's own (auto, photo) or MakeHuman's cards (meshes)

  - name: room
    module: avatarbooth.nodes.room.node:Room
    params:
      out: ${out}                # the exporter's folder: every AvatarReady is pushed to the open pages
      nice: 10                   # its copy of each avatar for the room yields the cores to the captures' stages
      port: 8770                 # open http://127.0.0.1:8770/ (a headset on the LAN: allow_remote: true + the printed token)
      allow_remote: false
