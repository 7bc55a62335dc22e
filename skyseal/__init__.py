"""skyseal: secure UAV operations over untrusted wireless links.

Subpackages: :mod:`skyseal.crypto` (envelope v1, sans-IO),
:mod:`skyseal.keyring` (fleet authority, identities, policy, keystore),
:mod:`skyseal.transport` (Zenoh), :mod:`skyseal.bridge_ros2` (drone gateway),
:mod:`skyseal.flight` (vehicle side) and the ``skyseal`` command.
"""

__version__ = "0.1.0"
