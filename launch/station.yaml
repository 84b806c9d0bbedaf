# The capture station on its real devices (paper §3): two Canon EOS bodies over PTP/USB
# (dslr_trigger · ptp) and a Kinect v2 (depth_grabber · kinect; `impl: realsense` for a RealSense).
# `launch/replay.yaml` is the same graph with `impl: player` for both device nodes.
#   avatarbooth devices --json                     # find the serials to put below
#   avatarbooth calibrate stereo ... --out station/calibration.json
#   avatarbooth calibrate background --device kinect --calibration station/calibration.json
#   avatarbooth launch launch/station.yaml         then   avatarbooth capture "Ada Lovelace"
# With a device missing, the launcher's preflight (the device nodes' own setup checks) fails before
# any process starts, naming each missing device (e.g. "camera c2 (serial ...) not found on USB:
# check that it is switched on, its USB cable ..."; "depth_grabber (kinect): the Kinect v2 depth
# grabber needs the `pylibfreenect2` driver ... pip install avatarbooth[kinect]").
station:
  name: station
  out: out
  store: captures
  capture_deadline_s: 120
  threads_per_node: 1          # OpenCV/BLAS threads per node process: the station parallelises across processes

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
      calibration: station/calibration.json
      max_in_flight: 8

  - name: dslr_trigger
    impl: ptp                  # any libgphoto2 camera: impl gphoto2 with cameras: {c1: {backend: gphoto2, serial: ..}, c2: ..}
    restart: never             # a missing camera is a setup problem: fail fast, do not loop
    ready_timeout_s: 30
    params:
      serials: {c1: "", c2: ""}          # EOS serial numbers of the top and bottom body
      calibration: station/calibration.json
      deadline_s: 10                     # per capture, retries included
      object_timeout_s: 3
      usb_timeout_ms: 3000
      max_skew_ms: 20
      settings:                          # paper §3.2; null = keep the body's own value (still checked)
        aperture: null                   # EOS codes, e.g. 0x40 = f/8
        shutter: null                    # e.g. 0x6D = 1/125 s
        iso: null                        # e.g. 0x48 = ISO 100
        white_balance: null              # a fixed preset; auto is warned
        min_battery_percent: 30

  - name: depth_grabber
    impl: kinect                         # kinect | realsense | orbbec | azure-kinect | player
    restart: never
    ready_timeout_s: 30
    params:
      calibration: station/calibration.json
      background: station/background.png
      serial: ""
      frames: 1
      timeout_ms: 2000
      pipeline: auto                     # kinect: opengl | opencl | cpu

  - name: landmark_detector
    module: avatarbooth.nodes.landmark_detector.node:LandmarkDetector
    replicas: 2
    params:
      limits: {}
      store: ${store}            # writes STORE/<id>/landmarks_preview.jpg for the console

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
