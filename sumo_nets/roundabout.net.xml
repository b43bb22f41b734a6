<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-12T20:55:59.480290+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="roundabout.nod.xml"/>
        <edge-files value="roundabout.edg.xml"/>
    </input>

    <output>
        <output-file value="roundabout.net.xml"/>
    </output>

    <processing>
        <roundabouts.guess value="false"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="235.00,235.00" convBoundary="0.00,0.00,470.00,470.00" origBoundary="-235.00,-235.00,235.00,235.00" projParameter="!"/>

    <edge id=":r0_0" function="internal">
        <lane id=":r0_0_0" index="0" speed="7.28" length="8.86" shape="276.49,239.80 274.35,240.13 272.58,241.12 271.19,242.76 270.17,245.06"/>
        <lane id=":r0_0_1" index="1" speed="8.91" length="13.69" shape="276.49,236.60 273.26,237.12 270.58,238.68 268.45,241.27 266.87,244.90"/>
    </edge>
    <edge id=":r0_2" function="internal">
        <lane id=":r0_2_0" index="0" speed="7.28" length="8.86" shape="270.17,224.94 271.19,227.24 272.58,228.88 274.35,229.87 276.49,230.20"/>
        <lane id=":r0_2_1" index="1" speed="8.09" length="11.13" shape="270.17,224.94 271.57,228.64 273.09,231.28 274.73,232.87 276.49,233.40"/>
    </edge>
    <edge id=":r0_4" function="internal">
        <lane id=":r0_4_0" index="0" speed="13.89" length="20.52" shape="270.17,224.94 271.87,230.77 272.43,235.00 271.87,239.23 270.17,245.06"/>
        <lane id=":r0_4_1" index="1" speed="13.89" length="20.52" shape="266.87,225.10 268.54,230.85 269.10,235.00 268.54,239.15 266.87,244.90"/>
    </edge>
    <edge id=":r1_0" function="internal">
        <lane id=":r1_0_0" index="0" speed="7.28" length="8.86" shape="230.20,276.49 229.87,274.35 228.88,272.58 227.24,271.19 224.94,270.17"/>
        <lane id=":r1_0_1" index="1" speed="8.91" length="13.69" shape="233.40,276.49 232.88,273.26 231.32,270.58 228.73,268.45 225.10,266.87"/>
    </edge>
    <edge id=":r1_2" function="internal">
        <lane id=":r1_2_0" index="0" speed="7.28" length="8.86" shape="245.06,270.17 242.76,271.19 241.12,272.58 240.13,274.35 239.80,276.49"/>
        <lane id=":r1_2_1" index="1" speed="8.09" length="11.13" shape="245.06,270.17 241.36,271.57 238.72,273.09 237.13,274.73 236.60,276.49"/>
    </edge>
    <edge id=":r1_4" function="internal">
        <lane id=":r1_4_0" index="0" speed="13.89" length="20.52" shape="245.06,270.17 239.23,271.87 235.00,272.43 230.77,271.87 224.94,270.17"/>
        <lane id=":r1_4_1" index="1" speed="13.89" length="20.52" shape="244.90,266.87 239.15,268.54 235.00,269.10 230.85,268.54 225.10,266.87"/>
    </edge>
    <edge id=":r2_0" function="internal">
        <lane id=":r2_0_0" index="0" speed="7.28" length="8.86" shape="199.83,245.06 198.81,242.76 197.42,241.12 195.65,240.13 193.51,239.80"/>
        <lane id=":r2_0_1" index="1" speed="8.09" length="11.13" shape="199.83,245.06 198.43,241.36 196.91,238.72 195.27,237.13 193.51,236.60"/>
    </edge>
    <edge id=":r2_2" function="internal">
        <lane id=":r2_2_0" index="0" speed="13.89" length="20.52" shape="199.83,245.06 198.13,239.23 197.57,235.00 198.13,230.77 199.83,224.94"/>
        <lane id=":r2_2_1" index="1" speed="13.89" length="20.52" shape="203.13,244.90 201.46,239.15 200.90,235.00 201.46,230.85 203.13,225.10"/>
    </edge>
    <edge id=":r2_4" function="internal">
        <lane id=":r2_4_0" index="0" speed="7.28" length="8.86" shape="193.51,230.20 195.65,229.87 197.42,228.88 198.81,227.24 199.83,224.94"/>
        <lane id=":r2_4_1" index="1" speed="8.91" length="13.69" shape="193.51,233.40 196.74,232.88 199.42,231.32 201.55,228.73 203.13,225.10"/>
    </edge>
    <edge id=":r3_0" function="internal">
        <lane id=":r3_0_0" index="0" speed="7.28" length="8.86" shape="239.80,193.51 240.13,195.65 241.12,197.42 242.76,198.81 245.06,199.83"/>
        <lane id=":r3_0_1" index="1" speed="8.91" length="13.69" shape="236.60,193.51 237.12,196.74 238.68,199.42 241.27,201.55 244.90,203.13"/>
    </edge>
    <edge id=":r3_2" function="internal">
        <lane id=":r3_2_0" index="0" speed="7.28" length="8.86" shape="224.94,199.83 227.24,198.81 228.88,197.42 229.87,195.65 230.20,193.51"/>
        <lane id=":r3_2_1" index="1" speed="8.09" length="11.13" shape="224.94,199.83 228.64,198.43 231.28,196.91 232.87,195.27 233.40,193.51"/>
    </edge>
    <edge id=":r3_4" function="internal">
        <lane id=":r3_4_0" index="0" speed="13.89" length="20.52" shape="224.94,199.83 230.77,198.13 235.00,197.57 239.23,198.13 245.06,199.83"/>
        <lane id=":r3_4_1" index="1" speed="13.89" length="20.52" shape="225.10,203.13 230.85,201.46 235.00,200.90 239.15,201.46 244.90,203.13"/>
    </edge>

    <edge id="in_0" from="f0" to="r0" priority="2">
        <lane id="in_0_0" index="0" speed="13.89" length="193.51" shape="470.00,239.80 276.49,239.80"/>
        <lane id="in_0_1" index="1" speed="13.89" length="193.51" shape="470.00,236.60 276.49,236.60"/>
    </edge>
    <edge id="in_1" from="f1" to="r1" priority="2">
        <lane id="in_1_0" index="0" speed="13.89" length="193.51" shape="230.20,470.00 230.20,276.49"/>
        <lane id="in_1_1" index="1" speed="13.89" length="193.51" shape="233.40,470.00 233.40,276.49"/>
    </edge>
    <edge id="in_2" from="f2" to="r2" priority="2">
        <lane id="in_2_0" index="0" speed="13.89" length="193.51" shape="0.00,230.20 193.51,230.20"/>
        <lane id="in_2_1" index="1" speed="13.89" length="193.51" shape="0.00,233.40 193.51,233.40"/>
    </edge>
    <edge id="in_3" from="f3" to="r3" priority="2">
        <lane id="in_3_0" index="0" speed="13.89" length="193.51" shape="239.80,0.00 239.80,193.51"/>
        <lane id="in_3_1" index="1" speed="13.89" length="193.51" shape="236.60,0.00 236.60,193.51"/>
    </edge>
    <edge id="out_0" from="r0" to="f0" priority="2">
        <lane id="out_0_0" index="0" speed="13.89" length="193.51" shape="276.49,230.20 470.00,230.20"/>
        <lane id="out_0_1" index="1" speed="13.89" length="193.51" shape="276.49,233.40 470.00,233.40"/>
    </edge>
    <edge id="out_1" from="r1" to="f1" priority="2">
        <lane id="out_1_0" index="0" speed="13.89" length="193.51" shape="239.80,276.49 239.80,470.00"/>
        <lane id="out_1_1" index="1" speed="13.89" length="193.51" shape="236.60,276.49 236.60,470.00"/>
    </edge>
    <edge id="out_2" from="r2" to="f2" priority="2">
        <lane id="out_2_0" index="0" speed="13.89" length="193.51" shape="193.51,239.80 0.00,239.80"/>
        <lane id="out_2_1" index="1" speed="13.89" length="193.51" shape="193.51,236.60 0.00,236.60"/>
    </edge>
    <edge id="out_3" from="r3" to="f3" priority="2">
        <lane id="out_3_0" index="0" speed="13.89" length="193.51" shape="230.20,193.51 230.20,0.00"/>
        <lane id="out_3_1" index="1" speed="13.89" length="193.51" shape="233.40,193.51 233.40,0.00"/>
    </edge>
    <edge id="ring_0_1" from="r0" to="r1" priority="3" spreadType="center" shape="270.00,235.00 269.87,238.05 269.47,241.08 268.81,244.06 267.89,246.97 266.72,249.79 265.31,252.50 263.67,255.08 261.81,257.50 259.75,259.75 257.50,261.81 255.08,263.67 252.50,265.31 249.79,266.72 246.97,267.89 244.06,268.81 241.08,269.47 238.05,269.87 235.00,270.00">
        <lane id="ring_0_1_0" index="0" speed="13.89" length="34.71" shape="270.17,245.06 269.39,247.52 268.17,250.47 266.70,253.30 264.98,256.00 263.04,258.53 260.88,260.88 258.53,263.04 256.00,264.98 253.30,266.70 250.47,268.17 247.52,269.39 245.06,270.17"/>
        <lane id="ring_0_1_1" index="1" speed="13.89" length="34.71" shape="266.87,244.90 266.39,246.42 265.27,249.11 263.92,251.70 262.36,254.16 260.58,256.47 258.62,258.62 256.47,260.58 254.16,262.36 251.70,263.92 249.11,265.27 246.42,266.39 244.90,266.87"/>
    </edge>
    <edge id="ring_1_2" from="r1" to="r2" priority="3" spreadType="center" shape="235.00,270.00 231.95,269.87 228.92,269.47 225.94,268.81 223.03,267.89 220.21,266.72 217.50,265.31 214.92,263.67 212.50,261.81 210.25,259.75 208.19,257.50 206.33,255.08 204.69,252.50 203.28,249.79 202.11,246.97 201.19,244.06 200.53,241.08 200.13,238.05 200.00,235.00">
        <lane id="ring_1_2_0" index="0" speed="13.89" length="34.71" shape="224.94,270.17 222.48,269.39 219.53,268.17 216.70,266.70 214.00,264.98 211.47,263.04 209.12,260.88 206.96,258.53 205.02,256.00 203.30,253.30 201.83,250.47 200.61,247.52 199.83,245.06"/>
        <lane id="ring_1_2_1" index="1" speed="13.89" length="34.71" shape="225.10,266.87 223.58,266.39 220.89,265.27 218.30,263.92 215.84,262.36 213.53,260.58 211.38,258.62 209.42,256.47 207.64,254.16 206.08,251.70 204.73,249.11 203.61,246.42 203.13,244.90"/>
    </edge>
    <edge id="ring_2_3" from="r2" to="r3" priority="3" spreadType="center" shape="200.00,235.00 200.13,231.95 200.53,228.92 201.19,225.94 202.11,223.03 203.28,220.21 204.69,217.50 206.33,214.92 208.19,212.50 210.25,210.25 212.50,208.19 214.92,206.33 217.50,204.69 220.21,203.28 223.03,202.11 225.94,201.19 228.92,200.53 231.95,200.13 235.00,200.00">
        <lane id="ring_2_3_0" index="0" speed="13.89" length="34.71" shape="199.83,224.94 200.61,222.48 201.83,219.53 203.30,216.70 205.02,214.00 206.96,211.47 209.12,209.12 211.47,206.96 214.00,205.02 216.70,203.30 219.53,201.83 222.48,200.61 224.94,199.83"/>
        <lane id="ring_2_3_1" index="1" speed="13.89" length="34.71" shape="203.13,225.10 203.61,223.58 204.73,220.89 206.08,218.30 207.64,215.84 209.42,213.53 211.38,211.38 213.53,209.42 215.84,207.64 218.30,206.08 220.89,204.73 223.58,203.61 225.10,203.13"/>
    </edge>
    <edge id="ring_3_0" from="r3" to="r0" priority="3" spreadType="center" shape="235.00,200.00 238.05,200.13 241.08,200.53 244.06,201.19 246.97,202.11 249.79,203.28 252.50,204.69 255.08,206.33 257.50,208.19 259.75,210.25 261.81,212.50 263.67,214.92 265.31,217.50 266.72,220.21 267.89,223.03 268.81,225.94 269.47,228.92 269.87,231.95 270.00,235.00">
        <lane id="ring_3_0_0" index="0" speed="13.89" length="34.71" shape="245.06,199.83 247.52,200.61 250.47,201.83 253.30,203.30 256.00,205.02 258.53,206.96 260.88,209.12 263.04,211.47 264.98,214.00 266.70,216.70 268.17,219.53 269.39,222.48 270.17,224.94"/>
        <lane id="ring_3_0_1" index="1" speed="13.89" length="34.71" shape="244.90,203.13 246.42,203.61 249.11,204.73 251.70,206.08 254.16,207.64 256.47,209.42 258.62,211.38 260.58,213.53 262.36,215.84 263.92,218.30 265.27,220.89 266.39,223.58 266.87,225.10"/>
    </edge>

    <junction id="f0" type="dead_end" x="470.00" y="235.00" incLanes="out_0_0 out_0_1" intLanes="" shape="470.00,235.00 470.00,228.60 470.00,235.00" fringe="outer"/>
    <junction id="f1" type="dead_end" x="235.00" y="470.00" incLanes="out_1_0 out_1_1" intLanes="" shape="235.00,470.00 241.40,470.00 235.00,470.00" fringe="outer"/>
    <junction id="f2" type="dead_end" x="0.00" y="235.00" incLanes="out_2_0 out_2_1" intLanes="" shape="0.00,235.00 0.00,241.40 0.00,235.00" fringe="outer"/>
    <junction id="f3" type="dead_end" x="235.00" y="0.00" incLanes="out_3_0 out_3_1" intLanes="" shape="235.00,0.00 228.60,0.00 235.00,0.00" fringe="outer"/>
    <junction id="r0" type="priority" x="270.00" y="235.00" incLanes="in_0_0 in_0_1 ring_3_0_0 ring_3_0_1" intLanes=":r0_0_0 :r0_0_1 :r0_2_0 :r0_2_1 :r0_4_0 :r0_4_1" shape="276.49,241.40 276.49,228.60 274.42,228.18 273.58,227.66 272.87,226.94 272.28,226.00 271.82,224.86 265.21,225.18 266.45,229.24 267.19,232.35 267.43,235.00 267.19,237.65 266.45,240.76 265.21,244.82 271.82,245.14 272.87,243.06 273.58,242.34 274.42,241.82 275.39,241.50">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>
    <junction id="r1" type="priority" x="235.00" y="270.00" incLanes="in_1_0 in_1_1 ring_0_1_0 ring_0_1_1" intLanes=":r1_0_0 :r1_0_1 :r1_2_0 :r1_2_1 :r1_4_0 :r1_4_1" shape="228.60,276.49 241.40,276.49 241.82,274.42 242.34,273.58 243.06,272.87 244.00,272.28 245.14,271.82 244.82,265.21 240.76,266.45 237.65,267.19 235.00,267.43 232.35,267.19 229.24,266.45 225.18,265.21 224.86,271.82 226.94,272.87 227.66,273.58 228.18,274.42 228.50,275.39">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>
    <junction id="r2" type="priority" x="200.00" y="235.00" incLanes="ring_1_2_0 ring_1_2_1 in_2_0 in_2_1" intLanes=":r2_0_0 :r2_0_1 :r2_2_0 :r2_2_1 :r2_4_0 :r2_4_1" shape="198.18,245.14 204.79,244.82 203.55,240.76 202.81,237.65 202.57,235.00 202.81,232.35 203.55,229.24 204.79,225.18 198.18,224.86 197.13,226.94 196.42,227.66 195.58,228.18 194.61,228.50 193.51,228.60 193.51,241.40 195.58,241.82 196.42,242.34 197.13,243.06 197.72,244.00">
        <request index="0" response="000000" foes="000000" cont="0"/>
        <request index="1" response="000000" foes="000000" cont="0"/>
        <request index="2" response="000000" foes="110000" cont="0"/>
        <request index="3" response="000000" foes="100000" cont="0"/>
        <request index="4" response="000100" foes="000100" cont="0"/>
        <request index="5" response="001100" foes="001100" cont="0"/>
    </junction>
    <junction id="r3" type="priority" x="235.00" y="200.00" incLanes="in_3_0 in_3_1 ring_2_3_0 ring_2_3_1" intLanes=":r3_0_0 :r3_0_1 :r3_2_0 :r3_2_1 :r3_4_0 :r3_4_1" shape="244.82,204.79 245.14,198.18 243.06,197.13 242.34,196.42 241.82,195.58 241.50,194.61 241.40,193.51 228.60,193.51 228.18,195.58 227.66,196.42 226.94,197.13 226.00,197.72 224.86,198.18 225.18,204.79 229.24,203.55 232.35,202.81 235.00,202.57 237.65,202.81 240.76,203.55">
        <request index="0" response="010000" foes="010000" cont="0"/>
        <request index="1" response="110000" foes="110000" cont="0"/>
        <request index="2" response="000000" foes="000000" cont="0"/>
        <request index="3" response="000000" foes="000000" cont="0"/>
        <request index="4" response="000000" foes="000011" cont="0"/>
        <request index="5" response="000000" foes="000010" cont="0"/>
    </junction>

    <connection from="in_0" to="ring_0_1" fromLane="0" toLane="0" via=":r0_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in_0" to="ring_0_1" fromLane="1" toLane="1" via=":r0_0_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in_1" to="ring_1_2" fromLane="0" toLane="0" via=":r1_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in_1" to="ring_1_2" fromLane="1" toLane="1" via=":r1_0_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in_2" to="ring_2_3" fromLane="0" toLane="0" via=":r2_4_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in_2" to="ring_2_3" fromLane="1" toLane="1" via=":r2_4_1" dir="r" state="m" visibility="9.00"/>
    <connection from="in_3" to="ring_3_0" fromLane="0" toLane="0" via=":r3_0_0" dir="r" state="m" visibility="9.00"/>
    <connection from="in_3" to="ring_3_0" fromLane="1" toLane="1" via=":r3_0_1" dir="r" state="m" visibility="9.00"/>
    <connection from="ring_0_1" to="out_1" fromLane="0" toLane="0" via=":r1_2_0" dir="r" state="M"/>
    <connection from="ring_0_1" to="out_1" fromLane="0" toLane="1" via=":r1_2_1" dir="r" state="M"/>
    <connection from="ring_0_1" to="ring_1_2" fromLane="0" toLane="0" via=":r1_4_0" dir="s" state="M"/>
    <connection from="ring_0_1" to="ring_1_2" fromLane="1" toLane="1" via=":r1_4_1" dir="s" state="M"/>
    <connection from="ring_1_2" to="out_2" fromLane="0" toLane="0" via=":r2_0_0" dir="r" state="M"/>
    <connection from="ring_1_2" to="out_2" fromLane="0" toLane="1" via=":r2_0_1" dir="r" state="M"/>
    <connection from="ring_1_2" to="ring_2_3" fromLane="0" toLane="0" via=":r2_2_0" dir="s" state="M"/>
    <connection from="ring_1_2" to="ring_2_3" fromLane="1" toLane="1" via=":r2_2_1" dir="s" state="M"/>
    <connection from="ring_2_3" to="out_3" fromLane="0" toLane="0" via=":r3_2_0" dir="r" state="M"/>
    <connection from="ring_2_3" to="out_3" fromLane="0" toLane="1" via=":r3_2_1" dir="r" state="M"/>
    <connection from="ring_2_3" to="ring_3_0" fromLane="0" toLane="0" via=":r3_4_0" dir="s" state="M"/>
    <connection from="ring_2_3" to="ring_3_0" fromLane="1" toLane="1" via=":r3_4_1" dir="s" state="M"/>
    <connection from="ring_3_0" to="out_0" fromLane="0" toLane="0" via=":r0_2_0" dir="r" state="M"/>
    <connection from="ring_3_0" to="out_0" fromLane="0" toLane="1" via=":r0_2_1" dir="r" state="M"/>
    <connection from="ring_3_0" to="ring_0_1" fromLane="0" toLane="0" via=":r0_4_0" dir="s" state="M"/>
    <connection from="ring_3_0" to="ring_0_1" fromLane="1" toLane="1" via=":r0_4_1" dir="s" state="M"/>

    <connection from=":r0_0" to="ring_0_1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_0" to="ring_0_1" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r0_2" to="out_0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r0_2" to="out_0" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r0_4" to="ring_0_1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r0_4" to="ring_0_1" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r1_0" to="ring_1_2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_0" to="ring_1_2" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r1_2" to="out_1" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r1_2" to="out_1" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r1_4" to="ring_1_2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r1_4" to="ring_1_2" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_0" to="out_2" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r2_0" to="out_2" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r2_2" to="ring_2_3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r2_2" to="ring_2_3" fromLane="1" toLane="1" dir="s" state="M"/>
    <connection from=":r2_4" to="ring_2_3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r2_4" to="ring_2_3" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_0" to="ring_3_0" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_0" to="ring_3_0" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_2" to="out_3" fromLane="0" toLane="0" dir="r" state="M"/>
    <connection from=":r3_2" to="out_3" fromLane="1" toLane="1" dir="r" state="M"/>
    <connection from=":r3_4" to="ring_3_0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":r3_4" to="ring_3_0" fromLane="1" toLane="1" dir="s" state="M"/>

    <roundabout nodes="r0 r1 r2 r3" edges="ring_0_1 ring_1_2 ring_2_3 ring_3_0"/>

</net>
