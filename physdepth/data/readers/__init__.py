"""Readers of datasets on disk: the generic folder format, KITTI, RobotCar and nuScenes."""
