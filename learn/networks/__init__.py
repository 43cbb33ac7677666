"""Depth and pose networks (ResNet encoders written here, trained from scratch)."""

from learn.networks.depth_decoder import DepthDecoder
from learn.networks.depth_net import ARCHS, Monodepth2, Monodepth2L, build_depth_net, disp_to_depth
from learn.networks.pose_net import PoseNet
from learn.networks.resnet import ResNetEncoder

__all__ = ["ARCHS", "DepthDecoder", "Monodepth2", "Monodepth2L", "PoseNet", "ResNetEncoder", "build_depth_net",
           "disp_to_depth"]
