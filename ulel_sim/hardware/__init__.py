"""CANopen (CiA 402) hardware side of the ULEL graph, and a simulated drive to test it.

``cia402``         power state machine (statusword/controlword, transitions), pure
``units``          drive integers <-> joint SI units, from validated config, pure
``od``             object dictionary / EDS of the EPOS-like drive, PDO layout
``virtual_drive``  simulated drives on a python-can virtual bus, moving ``integrate.Plant``
``bridge``         the bridge core (no rclpy) that ``ulel_sim.hardware_node`` wraps

Nothing here imports rclpy; ``ulel_sim/hardware_node.py`` is the ``hardware_bridge`` node.
"""
