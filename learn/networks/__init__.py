"""Depth and pose networks (ResNet encoders written here, trained from scratch)."""

from learn.networks.acmnet import ACMNet
from learn.networks.base import disp_to_depth
from learn.networks.depth_decoder import DepthDecoder
from learn.networks.depth_net import ARCHS, LIDAR_ARCHS, NETWORKS, Monodepth2, Monodepth2L, build_depth_net
from learn.networks.nlspn import NLSPN
from learn.networks.pose_net import PoseNet
from learn.networks.resnet import ResNetEncoder
from learn.networks.s2d import S2D
from learn.networks.san import SAN

__all__ = ["ARCHS", "LIDAR_ARCHS", "NETWORKS", "NLSPN", "S2D", "SAN", "ACMNet", "DepthDecoder", "Monodepth2",
           "Monodepth2L", "PoseNet", "ResNetEncoder", "build_depth_net", "disp_to_depth"]
