"""Python clients of a lidartouch service, on one HTTP library (httpx) and one overload policy
(:mod:`api.client.retry`): :class:`api.client.service.ServiceClient` (depth, any request) and
:class:`api.client.poses.HttpPoseSource` (the trainer's poses from a server)."""
