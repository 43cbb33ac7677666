"""Depth of many frames in one process (a drive, a folder of images, a video), for ``lidartouch
predict`` and the service client."""
