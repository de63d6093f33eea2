# The virtual rig: the drives hardware_bridge --virtual-drives and `ulel-rig ... --virtual`
# simulate. The schema (ulel_sim/hardware/rigfile.py) is the one of a real rig's file
# (config/rig_<name>.yaml): copy this file, set the bus, node ids, identity and constants of
# your drives, the homing of your mechanics, and drop the `virtual` section.
rig:
  name: virtual
  bus: {interface: loopback, channel: ulel-rig, bitrate: 1000000}   # a real rig: socketcan, can0
  joints:
    shoulder:
      node_id: 1
      identity: {vendor_id: 0xFB, product_code: 0x402}   # 0x1018:1 vendor (Maxon), :2 product
      gear_ratio: 160.0            # motor turns per joint turn
      gear_efficiency: 0.75
      torque_constant: 0.0603      # N m / A (Maxon RE 40, 48 V)
      rated_torque: 0.177          # N m at the motor (0x6076)
      rated_torque_unit: 0.001     # N m per LSB of 0x6076 (CiA 402: mN m)
      current_limit: 10.0          # A
      encoder_counts_per_rev: 4096 # counts per motor turn (1024 lines, quadrature)
      direction: 1                 # +1, or -1 if the motor turns against the joint
      position_offset: 41722       # counts at q = 0 after homing: written by `ulel-rig home`
      velocity_unit: rpm
      velocity_scale: 1.0
      torque_limit: 40.0           # N m at the joint (the bridge's last line, 0x6072)
      position_limits: [-0.35, 2.1]   # rad (limits.q_min / q_max of config/ulel.yaml)
      homing:
        method: -2                 # 0x6098: hard stop in the negative direction, then the index pulse
        speed_search: 0.3          # rad/s at the joint towards the hard stop
        speed_zero: 0.02           # rad/s back off the stop to the index pulse
        current_threshold: 3.0     # A: the hard stop is reached
        home_offset: 0             # counts the drive gives the reference (0x607C)
        reference_angle: -0.40     # rad: the joint angle at the reference (beyond q_min)
        timeout: 60.0              # s
    elbow:
      node_id: 2
      identity: {vendor_id: 0xFB, product_code: 0x402}
      gear_ratio: 100.0
      gear_efficiency: 0.75
      torque_constant: 0.0538      # N m / A (Maxon RE 30, 48 V)
      rated_torque: 0.0883
      rated_torque_unit: 0.001
      current_limit: 5.0
      encoder_counts_per_rev: 4096
      direction: 1
      position_offset: 3259        # counts at q = 0 after homing: written by `ulel-rig home`
      velocity_unit: rpm
      velocity_scale: 1.0
      torque_limit: 20.0
      position_limits: [0.0, 2.1]
      homing:
        method: -2
        speed_search: 0.3
        speed_zero: 0.02
        current_threshold: 2.0
        home_offset: 0
        reference_angle: -0.05
        timeout: 60.0
  virtual:                         # what the virtual drives simulate (the rig's truth)
    shoulder: {wake_counts: 123457, homed: true}    # hard stop: half a motor turn before the reference
    elbow: {wake_counts: -98765, homed: true}
