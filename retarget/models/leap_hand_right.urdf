<?xml version="1.0"?>
<!-- whirl: right LEAP Hand, kinematics only (no meshes).
     Frame: the palm frame of the LEAP Hand ("palm_lower" in the LEAP URDF, body "palm" in the
     MuJoCo Menagerie model). Joints are named by meaning; their LEAP motor index is in the
     <whirl:motor> comment and in retarget/convention.py. Axes, offsets and limits are the
     real hand's (LEAP Hand, MIT). Joint angles: 0 = flat open hand (simulator convention).
     Thumb limits follow the LEAP URDF: thumb_axl [-0.47, 2.443], thumb_mcp [-1.20, 1.90];
     the Menagerie MJCF gives [-0.349, 2.094] and [-0.47, 2.443] for the same two joints. -->
<robot name="whirl_leap_hand_right">
  <link name="palm"/>
  <link name="if_bs"/>
  <!-- motor 1 -->
  <joint name="index_flex" type="revolute">
    <origin xyz="-0.0070 0.0230 -0.0187" rpy="1.5707963267948966 1.5707963267948966 0"/>
    <parent link="palm"/>
    <child link="if_bs"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.314" upper="2.23" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="if_px"/>
  <!-- motor 0 -->
  <joint name="index_side" type="revolute">
    <origin xyz="-0.0122 0.0381 0.0145" rpy="-1.5707963267948966 0 1.5707963267948966"/>
    <parent link="if_bs"/>
    <child link="if_px"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.047" upper="1.047" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="if_md"/>
  <!-- motor 2 -->
  <joint name="index_pip" type="revolute">
    <origin xyz="0.015 0.0143 -0.013" rpy="1.5707963267948966 -1.5707963267948966 0"/>
    <parent link="if_px"/>
    <child link="if_md"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.506" upper="1.885" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="if_ds"/>
  <!-- motor 3 -->
  <joint name="index_dip" type="revolute">
    <origin xyz="0 -0.0361 0.0002" rpy="0 0 0"/>
    <parent link="if_md"/>
    <child link="if_ds"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.366" upper="2.042" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="index_tip"/>
  <joint name="index_tip_joint" type="fixed">
    <origin xyz="0 -0.048 0.015" rpy="0 0 0"/>
    <parent link="if_ds"/>
    <child link="index_tip"/>
  </joint>
  <link name="mf_bs"/>
  <!-- motor 5 -->
  <joint name="middle_flex" type="revolute">
    <origin xyz="-0.0071 -0.0224 -0.0187" rpy="1.5707963267948966 1.5707963267948966 0"/>
    <parent link="palm"/>
    <child link="mf_bs"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.314" upper="2.23" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="mf_px"/>
  <!-- motor 4 -->
  <joint name="middle_side" type="revolute">
    <origin xyz="-0.0122 0.0381 0.0145" rpy="-1.5707963267948966 0 1.5707963267948966"/>
    <parent link="mf_bs"/>
    <child link="mf_px"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.047" upper="1.047" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="mf_md"/>
  <!-- motor 6 -->
  <joint name="middle_pip" type="revolute">
    <origin xyz="0.015 0.0143 -0.013" rpy="1.5707963267948966 -1.5707963267948966 0"/>
    <parent link="mf_px"/>
    <child link="mf_md"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.506" upper="1.885" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="mf_ds"/>
  <!-- motor 7 -->
  <joint name="middle_dip" type="revolute">
    <origin xyz="0 -0.0361 0.0002" rpy="0 0 0"/>
    <parent link="mf_md"/>
    <child link="mf_ds"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.366" upper="2.042" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="middle_tip"/>
  <joint name="middle_tip_joint" type="fixed">
    <origin xyz="0 -0.048 0.015" rpy="0 0 0"/>
    <parent link="mf_ds"/>
    <child link="middle_tip"/>
  </joint>
  <link name="rf_bs"/>
  <!-- motor 9 -->
  <joint name="ring_flex" type="revolute">
    <origin xyz="-0.00709 -0.0678 -0.0187" rpy="1.5707963267948966 1.5707963267948966 0"/>
    <parent link="palm"/>
    <child link="rf_bs"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.314" upper="2.23" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="rf_px"/>
  <!-- motor 8 -->
  <joint name="ring_side" type="revolute">
    <origin xyz="-0.0122 0.0381 0.0145" rpy="-1.5707963267948966 0 1.5707963267948966"/>
    <parent link="rf_bs"/>
    <child link="rf_px"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.047" upper="1.047" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="rf_md"/>
  <!-- motor 10 -->
  <joint name="ring_pip" type="revolute">
    <origin xyz="0.015 0.0143 -0.013" rpy="1.5707963267948966 -1.5707963267948966 0"/>
    <parent link="rf_px"/>
    <child link="rf_md"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.506" upper="1.885" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="rf_ds"/>
  <!-- motor 11 -->
  <joint name="ring_dip" type="revolute">
    <origin xyz="0 -0.03609 0.0002" rpy="0 0 0"/>
    <parent link="rf_md"/>
    <child link="rf_ds"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.366" upper="2.042" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="ring_tip"/>
  <joint name="ring_tip_joint" type="fixed">
    <origin xyz="0 -0.048 0.015" rpy="0 0 0"/>
    <parent link="rf_ds"/>
    <child link="ring_tip"/>
  </joint>
  <link name="th_mp"/>
  <!-- motor 12 -->
  <joint name="thumb_cmc" type="revolute">
    <origin xyz="-0.0693 -0.0012 -0.0216" rpy="0 1.5707963267948966 0"/>
    <parent link="palm"/>
    <child link="th_mp"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.349" upper="2.094" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="th_bs"/>
  <!-- motor 13 -->
  <joint name="thumb_axl" type="revolute">
    <origin xyz="0 0.0143 -0.013" rpy="1.5707963267948966 -1.5707963267948966 0"/>
    <parent link="th_mp"/>
    <child link="th_bs"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.47" upper="2.443" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="th_px"/>
  <!-- motor 14 -->
  <joint name="thumb_mcp" type="revolute">
    <origin xyz="0 0.0145 -0.017" rpy="-1.5707963267948966 0 0"/>
    <parent link="th_bs"/>
    <child link="th_px"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.20" upper="1.90" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="th_ds"/>
  <!-- motor 15 -->
  <joint name="thumb_ip" type="revolute">
    <origin xyz="0 0.0466 0.0002" rpy="0 0 3.141592653589793"/>
    <parent link="th_px"/>
    <child link="th_ds"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-1.34" upper="1.88" effort="0.95" velocity="8.48"/>
  </joint>
  <link name="thumb_tip"/>
  <joint name="thumb_tip_joint" type="fixed">
    <origin xyz="0 -0.06 -0.015" rpy="0 0 0"/>
    <parent link="th_ds"/>
    <child link="thumb_tip"/>
  </joint>
</robot>
