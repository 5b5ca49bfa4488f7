<?xml version="1.0"?>
<mavlink>
  <!-- flysend: one UAV supporter maps an unknown grid and sends map cells to
       ground seekers ("Where to Fly, What to Send").
       Message id range 54000 - 54099: outside every id in the include graphs of
       common.xml and ardupilotmega.xml (tests/test_dialect.py checks this).
       Grid cells are 0-indexed (x, y), (0, 0) the lower-left cell. -->
  <include>common.xml</include>
  <version>1</version>
  <dialect>0</dialect>
  <enums>
    <enum name="FLYSEND_RUN_STATE">
      <description>State of the lockstep run carried by FLYSEND_STEP.</description>
      <entry name="FLYSEND_RUN_STATE_RUNNING" value="0">
        <description>The run goes on: step STEP begins.</description>
      </entry>
      <entry name="FLYSEND_RUN_STATE_FINISHED" value="1">
        <description>The run is over (every seeker at its goal or the step limit reached).</description>
      </entry>
      <entry name="FLYSEND_RUN_STATE_ABORTED" value="2">
        <description>The run was stopped before it finished.</description>
      </entry>
    </enum>
    <enum name="FLYSEND_STEP_STATUS">
      <description>An agent's state at the end of a step, carried by FLYSEND_STEP_DONE.</description>
      <entry name="FLYSEND_STEP_STATUS_OK" value="0">
        <description>Step done, the agent is still active.</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_ARRIVED" value="1">
        <description>The agent has reached its goal.</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_FAILED" value="2">
        <description>The agent cannot go on (for example: no path to its goal).</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_REQUESTED" value="3">
        <description>Not the end of the step: a seeker has sent its path request of the step (which the radio may lose), so the supporter may decide once every seeker has said so.</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_RESUMED" value="4">
        <description>Not the end of a step: the agent's process was restarted and resumed from its checkpoint of the end of step STEP; the clock re-publishes the current tick, the peers re-send what it may have missed.</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_VEHICLE_RESUMED" value="5">
        <description>Not the end of a step: the agent's vehicle process was restarted and resumed from its checkpoint (noticed during step STEP); for the record only.</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_READY" value="6">
        <description>Not a step: the agent's process has subscribed to all of its inputs and its outputs reach their consumers; the clock ticks step 0 once every agent it expects has said so (STEP is 0).</description>
      </entry>
      <entry name="FLYSEND_STEP_STATUS_SENT" value="7">
        <description>Not the end of a step: the supporter has sent every FLYSEND_MAP_CELLS message of step STEP (the seekers' barrier for that step); its vehicle command and its checkpoint follow, then its OK.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="54000" name="FLYSEND_PATH_REQUEST">
      <description>A seeker's path data rho(pi_hat, m) (paper eq. 5) and path-uncertainty fraction epsilon (eq. 6), sent to the supporter. A request whose way-points do not fit one payload is split over PART_COUNT frames that share SEEKER and STEP.</description>
      <field type="uint8_t" name="seeker">Seeker id.</field>
      <field type="uint32_t" name="step">Lockstep step the request belongs to.</field>
      <field type="double" name="epsilon">Path-uncertainty fraction, in [0, 1] (double: the value arrives exactly as computed).</field>
      <field type="uint16_t" name="goal_x">Goal cell x (0-indexed).</field>
      <field type="uint16_t" name="goal_y">Goal cell y (0-indexed).</field>
      <field type="uint8_t" name="part">Index of this part, 0 .. part_count - 1.</field>
      <field type="uint8_t" name="part_count">Number of parts of the request (at least 1).</field>
      <field type="uint8_t" name="count">Number of way-points in this part (at most 57).</field>
      <extensions/>
      <field type="uint16_t" name="pos_x">The seeker's current cell x (0-indexed), the first cell of its estimated path pi_hat; 65535 = not given.</field>
      <field type="uint16_t" name="pos_y">The seeker's current cell y (0-indexed); 65535 = not given.</field>
      <field type="uint16_t[57]" name="wp_x">Way-point x (0-indexed), ordered from the seeker towards its goal; the first COUNT entries are used.</field>
      <field type="uint16_t[57]" name="wp_y">Way-point y (0-indexed); the first COUNT entries are used.</field>
    </message>
    <message id="54001" name="FLYSEND_MAP_CELLS">
      <description>Map cells (o, x, y) from the supporter to one seeker, each packed into exactly b0 bits, MSB first. A message that does not fit one payload is split over PART_COUNT frames that share SEEKER, STEP and SEQ; its cells are the parts' cells in part order.</description>
      <field type="uint8_t" name="seeker">Target seeker id.</field>
      <field type="uint32_t" name="step">Lockstep step the cells were sent in.</field>
      <field type="uint16_t" name="seq">Per-seeker map-cells message sequence number (wraps).</field>
      <field type="uint8_t" name="b0">Bits per cell.</field>
      <field type="uint8_t" name="count">Number of cells in this frame.</field>
      <field type="uint8_t" name="part">Index of this part, 0 .. part_count - 1.</field>
      <field type="uint8_t" name="part_count">Number of parts of the message (at least 1).</field>
      <field type="uint8_t[244]" name="data">COUNT cells at B0 bits each, MSB-first bit stream, last byte zero-padded.</field>
    </message>
    <message id="54002" name="FLYSEND_SENSOR_PATCH">
      <description>A vehicle's sensor window, clipped to the map: WIDTH x HEIGHT occupancy values, row-major from the bottom row. Split over PART_COUNT frames of 242 values each (the last one shorter) when it does not fit one.</description>
      <field type="uint8_t" name="agent">Vehicle id.</field>
      <field type="uint32_t" name="step">Lockstep step of the observation.</field>
      <field type="uint16_t" name="x0">Lower-left cell x of the window (0-indexed).</field>
      <field type="uint16_t" name="y0">Lower-left cell y of the window (0-indexed).</field>
      <field type="uint8_t" name="width">Window width in cells.</field>
      <field type="uint8_t" name="height">Window height in cells.</field>
      <field type="uint8_t" name="part">Index of this part, 0 .. part_count - 1.</field>
      <field type="uint8_t" name="part_count">Number of parts: ceil(width * height / 242).</field>
      <field type="uint8_t[242]" name="values">Occupancy 0..100 of the window cells part * 242 onwards, row-major from the bottom row.</field>
    </message>
    <message id="54003" name="FLYSEND_STEP">
      <description>Lockstep clock tick from the clock owner: step STEP begins (or the run has ended).</description>
      <field type="uint32_t" name="step">The step that begins.</field>
      <field type="uint8_t" name="state" enum="FLYSEND_RUN_STATE">Run state.</field>
    </message>
    <message id="54004" name="FLYSEND_STEP_DONE">
      <description>An agent has finished its part of step STEP.</description>
      <field type="uint8_t" name="agent">Agent id.</field>
      <field type="uint32_t" name="step">The step finished.</field>
      <field type="uint8_t" name="status" enum="FLYSEND_STEP_STATUS">The agent's state.</field>
    </message>
    <message id="54005" name="FLYSEND_CELLS_ACK">
      <description>A seeker acknowledges FLYSEND_MAP_CELLS messages (with cells) it received: SEQ, the newest one, and seq - 1 - i (modulo 2^16) for each bit i set in BITMAP, a window over the 32 before it. Resent cells travel in new messages, so a lost seq is never filled in and a cumulative ack would stall at it.</description>
      <field type="uint8_t" name="seeker">Acknowledging seeker id.</field>
      <field type="uint16_t" name="seq">Newest received seq.</field>
      <field type="uint32_t" name="bitmap">Bit i set: seq - 1 - i also received.</field>
    </message>
  </messages>
</mavlink>
