"""odufinder: the Python client of the odufinder recognition service.

    import odufinder
    with odufinder.Client("localhost:50051") as c:
        r = c.recognize("crop.jpg")
        print("unknown" if r.unknown else r.best.label)

The gRPC stubs (odufinder.v1) are generated from proto/ when the project is built.
"""

from ._client import (DEFAULT_PORT, AddViewResult, Box, Client, Detection, Error, Evidence,
                      Keypoint, ModelStats,
                      ObjectInfo, Point, Recognition, RetrainProgress, StageTimes, Stats,
                      ViewInfo, channel_target)
from ._image import encode_png
from ._version import __version__

__all__ = ["DEFAULT_PORT", "AddViewResult", "Box", "Client", "Detection", "Error", "Evidence",
           "Keypoint", "ModelStats", "ObjectInfo", "Point", "Recognition", "RetrainProgress", "StageTimes", "Stats",
           "ViewInfo", "channel_target", "encode_png", "__version__"]
