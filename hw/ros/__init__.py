"""The ROS path: an arm and its camera over a rosbridge v2 websocket, both ends of it.

The client (what ``miil live --robot ros`` drives):

- ``client``: ``RosDriver``, a ``robots.interface.Driver`` on roslibpy, over ``goal_client`` (its
  FollowJointTrajectory and recovery goals, ``TrajectoryResult``), ``camera_feed`` (the camera
  subscription, held only while clouds are wanted), ``stamp_clock`` (``StampClock``: a sender's
  header stamps on the local clock) and ``roslibpy_shims`` (what roslibpy lacks: CBOR, statuses);

the bridge (``miil bridge``):

- ``server``: ``serve`` (a rosbridge v2 server for any ``Driver``, in its own thread) around
  ``protocol.Bridge``, which parses each client message and dispatches its operation to a seam:
  ``streams`` (topics, peers, subscription streams), ``publishers`` (state, clouds, tf),
  ``action_server`` (goals, ROS 1 as topics or ROS 2 as operations), ``services`` (stop, recover,
  rosapi) and ``commander`` (the commanding client, the watchdogs); driver calls run on
  ``driver_threads``; ``actions`` is the goal state machine;

both ends:

- ``dialect``: the ROS 1 / ROS 2 difference, chosen once from ``ros_version``; ``tf``: transforms
  and ``TfBuffer``; ``codec``: the wire codec (JSON and CBOR frames, ``JointTrajectory`` to
  arrays); ``pointcloud2``: ``sensor_msgs/PointCloud2`` to and from NumPy, headers and stamps;
- ``settings``: ``RosConfig``, the ``[ros]`` table (names, types, rates, timeouts).

Neither side imports the other's modules (``lint-imports`` checks it), and this package face
imports nothing: import by module (``from hw.ros.client import RosDriver``). See docs/hw.md, "ROS".
"""

__all__: list[str] = []
