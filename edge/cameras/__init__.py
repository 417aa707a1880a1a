"""Camera drivers' host side: pure conversions (device data -> Frame) and device plumbing.

Pure modules (numpy only, no device, no runner): ``clock`` (device time -> host monotonic),
``gravity`` (IMU low-pass, fixed mounting), ``units`` (depth units), ``oakd_convert``
(depthai messages -> Frame; it only calls methods on the messages it is given),
``kinect2_convert`` (libfreenect2 registration output -> Frame).

Plumbing: ``oakd_device`` (depthai pipelines: the hardware builder, MCAP record/replay),
``kinect2_device`` (pylibfreenect2), ``probe`` (what is connected and installed).
Nothing here imports depthai or pylibfreenect2 at module level.
"""
