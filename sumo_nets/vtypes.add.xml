<?xml version="1.0" encoding="UTF-8"?>
<!-- Vehicle types of the charsim co-simulation; load with `sumo -a vtypes.add.xml`.

     background: human-driven traffic, a mix of five Krauss drivers from timid to
     aggressive. speedFactor scales the lane speed limit (speedDev spreads it per
     vehicle), tau is the desired time headway [s], accel/decel [m/s^2], sigma the
     driver imperfection [0..1], lcAssertive the willingness to accept small gaps
     when changing lanes (1 = default). tau stays >= 1 s, SUMO's default step length:
     Krauss is collision-free only while tau >= the step length.
     charsim_rl: vehicles driven by the policy; sigma=0 so SUMO adds no noise of its own.
-->
<additional xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/additional_file.xsd">
    <vTypeDistribution id="background">
        <vType id="bg_timid" probability="0.15" vClass="passenger" length="4.8" minGap="3.0"
               speedFactor="0.85" speedDev="0.05" tau="2.0" accel="1.8" decel="3.5"
               emergencyDecel="9.0" sigma="0.6" lcAssertive="0.5" color="0,128,255"/>
        <vType id="bg_calm" probability="0.25" vClass="passenger" length="4.5" minGap="2.5"
               speedFactor="0.95" speedDev="0.05" tau="1.5" accel="2.2" decel="4.0"
               emergencyDecel="9.0" sigma="0.5" lcAssertive="0.8" color="0,200,200"/>
        <vType id="bg_normal" probability="0.30" vClass="passenger" length="4.5" minGap="2.5"
               speedFactor="1.0" speedDev="0.1" tau="1.2" accel="2.6" decel="4.5"
               emergencyDecel="9.0" sigma="0.5" lcAssertive="1.0" color="200,200,200"/>
        <vType id="bg_brisk" probability="0.20" vClass="passenger" length="4.5" minGap="2.0"
               speedFactor="1.1" speedDev="0.1" tau="1.05" accel="3.0" decel="5.0"
               emergencyDecel="9.0" sigma="0.4" lcAssertive="1.5" color="255,200,0"/>
        <vType id="bg_aggressive" probability="0.10" vClass="passenger" length="4.3" minGap="1.5"
               speedFactor="1.2" speedDev="0.1" tau="1.0" accel="3.5" decel="6.0"
               emergencyDecel="9.0" sigma="0.3" lcAssertive="3.0" color="255,100,0"/>
    </vTypeDistribution>
    <vType id="charsim_rl" vClass="passenger" length="5.0" minGap="2.5" speedFactor="1.0"
           speedDev="0.0" tau="1.0" accel="2.6" decel="4.5" emergencyDecel="9.0" sigma="0.0"
           color="red"/>
</additional>
