"""Real capture devices of the station (paper §3) and their calibration (paper §3.2).

Modules:
    ptp_codec   PTP (ISO 15740) USB bulk containers, codes, DeviceInfo and ObjectInfo
    ptp_eos     the Canon EOS datasets: SetDevicePropValueEx data, GetEvent records, ImageFormat
    ptp_trace   reader for `gphoto2 --debug` logs (the hex dumps of every USB packet)
    ptp_usb     PTP transactions over a pyusb device (command, data, response, class requests)
    eos         Canon EOS remote-capture session logic and the synchronised stereo pair
    sim_camera  a simulated EOS body as a pyusb backend (usb.backend.IBackend), with faults
    depth       RealSense / Kinect v2 adapters producing the 512x424 uint16 mm DepthFrame
    depth_node  the depth_grabber device nodes' shared body (store writes, DepthFrame)
    calibrate   chessboard stereo calibration, background plate and floor-plane fit
    commands    `avatarbooth devices` and `avatarbooth calibrate ...`

Heavy or optional imports (cv2, pyrealsense2, pylibfreenect2) stay inside functions.
"""
