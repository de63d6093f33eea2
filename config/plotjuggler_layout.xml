<?xml version='1.0' encoding='UTF-8'?>
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="ulel session" containers="1">
   <Container>
    <DockSplitter orientation="-" count="5" sizes="0.200000;0.200000;0.200000;0.200000;0.200000">
     <DockArea name="Joint angle q and reference q_d">
      <plot mode="TimeSeries" flip_x="false" flip_y="false" style="Lines">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="q shoulder [rad]" color="#1f77b4"/>
       <curve name="q elbow [rad]" color="#d62728"/>
       <curve name="q_d shoulder [rad]" color="#2ca02c"/>
       <curve name="q_d elbow [rad]" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="Tracking error e = q - q_d">
      <plot mode="TimeSeries" flip_x="false" flip_y="false" style="Lines">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="e shoulder [rad]" color="#1f77b4"/>
       <curve name="e elbow [rad]" color="#d62728"/>
      </plot>
     </DockArea>
     <DockArea name="Commanded torque u">
      <plot mode="TimeSeries" flip_x="false" flip_y="false" style="Lines">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="u shoulder [N m]" color="#1f77b4"/>
       <curve name="u elbow [N m]" color="#d62728"/>
      </plot>
     </DockArea>
     <DockArea name="Super-twisting gains K1, K2">
      <plot mode="TimeSeries" flip_x="false" flip_y="false" style="Lines">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="K1 shoulder" color="#1f77b4"/>
       <curve name="K1 elbow" color="#d62728"/>
       <curve name="K2 shoulder" color="#2ca02c"/>
       <curve name="K2 elbow" color="#ff7f0e"/>
      </plot>
     </DockArea>
     <DockArea name="PSO cost J">
      <plot mode="TimeSeries" flip_x="false" flip_y="false" style="Lines">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="J shoulder" color="#1f77b4"/>
       <curve name="J elbow" color="#d62728"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <Plugins>
  <plugin ID="DataLoad ROS2 bags"/>
  <plugin ID="ROS2 Topic Subscriber"/>
  <plugin ID="Foxglove Bridge Client"/>
 </Plugins>
 <customMathEquations>
  <snippet name="q shoulder [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[4]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="q elbow [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[5]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="q_d shoulder [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[8]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="q_d elbow [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[9]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="e shoulder [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[14]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="e elbow [rad]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[15]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="u shoulder [N m]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[24]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="u elbow [N m]">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[25]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="K1 shoulder">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[26]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="K1 elbow">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[27]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="K2 shoulder">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[28]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="K2 elbow">
   <global></global>
   <function>return value</function>
   <linked_source>/controller_state/data[29]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="J shoulder">
   <global></global>
   <function>return value</function>
   <linked_source>/pso/status/data[2]</linked_source>
   <additional_sources/>
  </snippet>
  <snippet name="J elbow">
   <global></global>
   <function>return value</function>
   <linked_source>/pso/status/data[3]</linked_source>
   <additional_sources/>
  </snippet>
 </customMathEquations>
 <snippets/>
</root>
