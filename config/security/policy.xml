<?xml version="1.0" encoding="UTF-8"?>
<!-- SROS2 access-control policy of the ulel graph (policy format 0.2.0, ros2/sros2).
     One enclave per node: each node is started with the ROS argument enclave = /ulel/<node> (README).
     /torque_command is published by st_smc_controller alone, /gains by pso_gain_server
     alone, /reference and /disturbance by reference_generator alone; the parameter,
     ~/rearm and ~/estop services and the bridge's lifecycle services are called by the
     operator enclave alone; /estop is
     published by the operator and the estop_button enclave. Everything not granted is
     denied (DDS security default). Used only with a Fast DDS built with the security
     plugins (a full ROS 2 install): see README, "Security". -->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/ulel/plant_sim">
      <profiles>
        <profile ns="/" node="plant_sim">
          <topics publish="ALLOW">
            <topic>joint_states</topic>
            <topic>clock</topic>
            <topic>session/done</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>torque_command</topic>
            <topic>reference</topic>
            <topic>disturbance</topic>
            <topic>estop</topic>
            <topic>session/ready</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
            <service>~/rearm</service>
            <service>~/estop</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/hardware_bridge">
      <profiles>
        <profile ns="/" node="hardware_bridge">
          <topics publish="ALLOW">
            <topic>joint_states</topic>
            <topic>clock</topic>
            <topic>session/done</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
            <topic>~/transition_event</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>torque_command</topic>
            <topic>reference</topic>
            <topic>disturbance</topic>
            <topic>estop</topic>
            <topic>session/ready</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
            <service>~/rearm</service>
            <service>~/estop</service>
            <service>~/change_state</service>
            <service>~/get_state</service>
            <service>~/get_available_states</service>
            <service>~/get_available_transitions</service>
            <service>~/get_transition_graph</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/st_smc_controller">
      <profiles>
        <profile ns="/" node="st_smc_controller">
          <topics publish="ALLOW">
            <topic>torque_command</topic>
            <topic>controller_state</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>reference</topic>
            <topic>gains</topic>
            <topic>estop</topic>
            <topic>session/done</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
            <service>~/rearm</service>
            <service>~/estop</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/pso_gain_server">
      <profiles>
        <profile ns="/" node="pso_gain_server">
          <topics publish="ALLOW">
            <topic>gains</topic>
            <topic>pso/status</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>controller_state</topic>
            <topic>session/done</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/reference_generator">
      <profiles>
        <profile ns="/" node="reference_generator">
          <topics publish="ALLOW">
            <topic>reference</topic>
            <topic>disturbance</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>session/done</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/session_recorder">
      <profiles>
        <profile ns="/" node="session_recorder">
          <topics publish="ALLOW">
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
            <topic>session/ready</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>clock</topic>
            <topic>joint_states</topic>
            <topic>reference</topic>
            <topic>disturbance</topic>
            <topic>torque_command</topic>
            <topic>controller_state</topic>
            <topic>gains</topic>
            <topic>pso/status</topic>
            <topic>estop</topic>
            <topic>diagnostics</topic>
            <topic>session/done</topic>
            <topic>session/ready</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/live_view">
      <profiles>
        <profile ns="/" node="live_view">
          <topics publish="ALLOW">
            <topic>rosout</topic>
            <topic>parameter_events</topic>
            <topic>diagnostics</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>joint_states</topic>
            <topic>reference</topic>
            <topic>torque_command</topic>
            <topic>controller_state</topic>
            <topic>gains</topic>
            <topic>pso/status</topic>
            <topic>diagnostics</topic>
            <topic>session/done</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/operator">
      <profiles>
        <profile ns="/" node="operator">
          <topics publish="ALLOW">
            <topic>estop</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>diagnostics</topic>
            <topic>estop</topic>
            <topic>parameter_events</topic>
            <topic>session/done</topic>
            <topic>session/ready</topic>
            <topic>hardware_bridge/transition_event</topic>
          </topics>
          <services request="ALLOW">
            <service>plant_sim/describe_parameters</service>
            <service>plant_sim/get_parameter_types</service>
            <service>plant_sim/get_parameters</service>
            <service>plant_sim/list_parameters</service>
            <service>plant_sim/set_parameters</service>
            <service>plant_sim/set_parameters_atomically</service>
            <service>plant_sim/get_type_description</service>
            <service>hardware_bridge/describe_parameters</service>
            <service>hardware_bridge/get_parameter_types</service>
            <service>hardware_bridge/get_parameters</service>
            <service>hardware_bridge/list_parameters</service>
            <service>hardware_bridge/set_parameters</service>
            <service>hardware_bridge/set_parameters_atomically</service>
            <service>hardware_bridge/get_type_description</service>
            <service>st_smc_controller/describe_parameters</service>
            <service>st_smc_controller/get_parameter_types</service>
            <service>st_smc_controller/get_parameters</service>
            <service>st_smc_controller/list_parameters</service>
            <service>st_smc_controller/set_parameters</service>
            <service>st_smc_controller/set_parameters_atomically</service>
            <service>st_smc_controller/get_type_description</service>
            <service>pso_gain_server/describe_parameters</service>
            <service>pso_gain_server/get_parameter_types</service>
            <service>pso_gain_server/get_parameters</service>
            <service>pso_gain_server/list_parameters</service>
            <service>pso_gain_server/set_parameters</service>
            <service>pso_gain_server/set_parameters_atomically</service>
            <service>pso_gain_server/get_type_description</service>
            <service>reference_generator/describe_parameters</service>
            <service>reference_generator/get_parameter_types</service>
            <service>reference_generator/get_parameters</service>
            <service>reference_generator/list_parameters</service>
            <service>reference_generator/set_parameters</service>
            <service>reference_generator/set_parameters_atomically</service>
            <service>reference_generator/get_type_description</service>
            <service>session_recorder/describe_parameters</service>
            <service>session_recorder/get_parameter_types</service>
            <service>session_recorder/get_parameters</service>
            <service>session_recorder/list_parameters</service>
            <service>session_recorder/set_parameters</service>
            <service>session_recorder/set_parameters_atomically</service>
            <service>session_recorder/get_type_description</service>
            <service>live_view/describe_parameters</service>
            <service>live_view/get_parameter_types</service>
            <service>live_view/get_parameters</service>
            <service>live_view/list_parameters</service>
            <service>live_view/set_parameters</service>
            <service>live_view/set_parameters_atomically</service>
            <service>live_view/get_type_description</service>
            <service>plant_sim/rearm</service>
            <service>plant_sim/estop</service>
            <service>hardware_bridge/rearm</service>
            <service>hardware_bridge/estop</service>
            <service>hardware_bridge/change_state</service>
            <service>hardware_bridge/get_state</service>
            <service>hardware_bridge/get_available_states</service>
            <service>hardware_bridge/get_available_transitions</service>
            <service>hardware_bridge/get_transition_graph</service>
            <service>st_smc_controller/rearm</service>
            <service>st_smc_controller/estop</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/ulel/estop_button">
      <profiles>
        <profile ns="/" node="estop_button">
          <topics publish="ALLOW">
            <topic>estop</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
