# coolserve example configuration: one 8-GPU inference node beside vLLM, one rack cooling unit
# on Modbus TCP. Copy to /etc/coolserve/coolserve.yaml and edit. Validate with
#   coolserve --config /etc/coolserve/coolserve.yaml config check
# Every value can also be set from the environment: COOLSERVE__<SECTION>__<FIELD>=value
# (e.g. COOLSERVE__COOLING_UNIT__HOST=10.0.0.20). Omitted fields take the defaults shown by
# `coolserve config show`. Units are in every field name (_c, _m3s, _mhz, _s, _w).

# --- the plant: what the controllers assume about the rack -------------------------------------
plant:
  rack:
    # Servers x GPUs per server must equal the GPUs the GPU adapter sees (gpu.device_indices).
    # With gpu.adapter nvml that is the GPUs of this host.
    n_servers: 1
    gpus_per_server: 8
    # Base power of a server that is on (W) and in standby (W), for sizing and the MPC model.
    server_base_power_w: 500.0
    server_standby_power_w: 30.0
  # Other plant sections (air, gpu_power, gpu_thermal, cooling_power, serving) hold the fitted
  # physical parameters of docs/plant.md; leave them at their defaults unless you refit them.

# --- limits: actuator bounds and thermal limits ------------------------------------------------
# Thermal limits outrank every optimizer and every REST override: a GPU above gpu_hard_max_c
# puts the daemon in safe mode (coldest supply, most airflow, lowest clocks) for safe_mode_hold_s,
# whatever is overridden.
limits:
  supply_min_c: 18.0        # supply-air setpoint range of the cooling unit (deg C)
  supply_max_c: 27.0
  airflow_min_m3s: 0.9      # airflow range (m3/s); fan % = airflow / cooling_unit.max_airflow_m3s
  airflow_max_m3s: 3.0
  cold_max_c: 27.0          # server inlet (cold aisle) limit, ASHRAE recommended
  return_max_c: 45.0        # return-air limit
  gpu_max_c: 55.0           # soft GPU limit the optimizers (DVFS, MPC) respect
  gpu_hard_max_c: 80.0      # hard GPU limit: above it, safe mode
  safe_mode_hold_s: 120.0   # safe mode lasts at least this long after its last trigger (s)

# --- job classes (paper Table III): S / M / L from context and generated tokens ----------------
classes:
  s_context_tokens: 256
  s_generated_tokens: 100
  m_context_tokens: 1024
  m_generated_tokens: 350

# --- DVFS: the clock of each job (eq. 10) ------------------------------------------------------
dvfs:
  profile_path: null        # null: the shipped V100 / Llama-2-7B profile; else a profile JSON
  solver: enumerate         # enumerate | milp
  min_hold_s: 2.0           # a pool clock is lowered only after holding this long
  hysteresis_mhz: 50.0
  idle_clock: min           # clock of GPUs in no pool: min | default
  clock_map_mode: snap_down # profile clock -> device clock: snap_down | ratio
  live_temperature_offset: true
  # Queue boost: with every server on and queued jobs near their bounds, raise all pools'
  # clock floor (costs cooling energy; docs/evaluation.md "Queue boost"). Off by default.
  queue_boost: false
  boost_trigger: expected_wait  # expected_wait (s) | waiting (jobs per pool)
  boost_up_wait_s: 5.0
  boost_down_wait_s: 2.0

# --- TP pool mix (MILP, eq. 8) every window ------------------------------------------------------
tp:
  window_s: 300.0
  modes: [2, 4, 8]          # TP degrees; each must divide plant.rack.gpus_per_server
  solver: auto              # auto | highs | cbc
  reconfig_cost_s: 60.0     # time a vLLM server needs to start, charged against a switch
  capacity_headroom_frac: 0.5   # keep half of each pool's profiled capacity free (latency tail)
  min_pools: 1
  scale_in_stabilization_s: 1800.0  # plan for the highest demand of the last 30 min (no flapping)

# --- prompt lanes: long and short prompts on separate pools (coolserve policy) -----------------
lanes:
  enabled: true
  prompt_threshold_tokens: 1024   # prompts with at least this many tokens take the long lane
  gen_token_weight: 24.0          # job work = prompt + 24 x generated tokens (lane sizing)
  initial_long_share: 0.7         # long lane's share of the work until measured
  share_tau_s: 1800.0
  overflow_ratio: 4.0             # long jobs spill to the short lane while its load is 4x lower

# --- job priority: the order a pool starts its waiting requests (coolserve policy) --------------
priority:
  mode: shortest_prompt       # shortest_prompt | class | class_then_prompt | fcfs (vLLM default)
  honor_client_priority: true # a request's own "priority" field is kept
  aging_per_s: 0.0            # > 0: later arrivals overtake a job only for (its prompt - theirs) / this s
  # any mode but fcfs launches vLLM with --scheduling-policy priority (unless extra_args has one)

# --- sizing: servers kept on, every period ---------------------------------------------------------
sizing:
  period_s: 1800.0
  headroom_frac: 0.45        # plan servers at <= 69 % of TP8 saturation (docs/evaluation.md)
  min_servers: 1
  queue_guard_waiting_per_pool: 8.0  # this many waiting jobs per pool re-plan at once ...
  queue_guard_boost_frac: 0.5        # ... for 1.5 x the demand
  scale_in_stabilization_s: 1800.0   # servers go to standby only after 30 min of lower demand

# --- cooling: MPC (eq. 9), or the PID baseline --------------------------------------------------
mpc:
  sample_s: 60.0             # the paper's 30-60 s; a switched server re-decides at once
  horizon_steps: 2
  supply_slew_c_per_step: 4.0  # per step: 2 K / 30 s
  airflow_slew_m3s_per_step: 1.0
  temp_margin_c: 0.5
  gpu_target_c: 43.6         # coolserve's operating level (docs/cooling-control.md)
  gpu_target_of: mean        # mean of the powered-on GPUs, or hottest (every GPU)
pid:
  return_setpoint_c: 32.0
  sample_s: 30.0
  fixed_airflow_m3s: 2.5

# --- serving: one vLLM OpenAI server process per TP pool ------------------------------------------
serving:
  backend: vllm             # vllm | sim (simulated HTTP pools, no GPU)
  model: meta-llama/Llama-2-7b-hf
  served_model_name: llama-2-7b
  launch_command: [python, -m, vllm.entrypoints.openai.api_server]  # python: the daemon's own
  extra_args: [--dtype, float16]
  base_port: 8100           # pool i listens on base_port + i (localhost)
  health_timeout_s: 300.0   # weights loading; a pool not ready by then is a failed start
  drain_timeout_s: 600.0
  restart_backoff_s: 2.0    # a crashed server restarts with exponential backoff
  restart_backoff_max_s: 60.0
  log_dir: /var/log/coolserve/vllm

# --- proxy: the OpenAI-compatible endpoint clients use --------------------------------------------
proxy:
  host: 0.0.0.0
  port: 8000
  max_body_bytes: 4194304
  upstream_timeout_s: 600.0
  retry_after_s: 5          # Retry-After of a 503 when no pool is ready
  drain_timeout_s: 60.0     # at stop: requests in flight get this long to finish (systemd: 120 s)

# --- forecaster: token demand for sizing and the TP window --------------------------------------
forecaster:
  model_path: null          # null: the shipped LSTM (use_default_model) with fallbacks
  use_default_model: true
  fallback: ridge           # ridge | persistence
  prior_tokens_per_s: null  # demand assumed before any is observed; null: unknown, all servers on
  max_window_dip: 10        # the LSTM skips a window with a step 10x below its median (idle)
  max_step_ratio: 3         # ...and a forecast 3x off the last step; persistence answers

# --- classifier: predicted job class of a request ------------------------------------------------
classifier:
  kind: default             # default (TF-IDF) | transformer | length
  model_path: null
  client_history: true
  quantize: dynamic_int8    # transformer path: int8 Linear layers (p99 25 vs 58 ms); none = float32

# --- GPU adapter ----------------------------------------------------------------------------------
gpu:
  adapter: nvml             # nvml (needs root for locked clocks) | sim
  device_indices: null      # null: every GPU of the host
  memory_clock_mhz: null    # null: the highest memory clock's graphics-clock list
  restore_on_exit: true     # restore every GPU control the daemon changed when it stops
  background_writes: true   # clock writes on a worker thread, off the proxy's event loop
  read_poll_s: 1.0          # readings polled on a worker thread every 1 s (0: on the loop)
  read_stale_s: 10.0        # a reading older than this is failed telemetry (safe mode)

# --- cooling unit (Modbus TCP; defaults: Vertiv Liebert iCOM v4 map, docs/cooling-unit.md) ---------
cooling_unit:
  adapter: modbus           # modbus | sim
  host: 10.0.0.20
  port: 502
  unit_id: 1
  timeout_s: 3.0
  retries: 1
  background_io: true       # Modbus I/O on a worker thread: a lost unit never blocks the proxy
  poll_s: 5.0               # reading refresh; older than 3 x poll_s counts as unreachable
  heartbeat_s: 10.0         # must be shorter than bms_timeout_min * 60
  bms_timeout_min: 5.0      # the unit takes control back this long after our last write
  max_airflow_m3s: 3.0      # airflow at 100 % fan
  supply_setpoint: {register_number: 40020, data_type: int16, scale: 1.0, unit: C}
  fan_max_pct: {register_number: 40019, data_type: int16, scale: 1.0, unit: '%'}
  bms_timeout: {register_number: 40448, data_type: int16, scale: 1.0, unit: min}
  # Measurement points: PLACEHOLDER register numbers, take them from your unit's Modbus map
  # (unset ones read as NaN; the MPC needs return_temp).
  supply_temp: {register_number: 40101, table: holding, data_type: int16, scale: 10.0, unit: C}
  return_temp: {register_number: 40102, table: holding, data_type: int16, scale: 10.0, unit: C}
  fan_speed_pct: {register_number: 40103, table: holding, data_type: int16, scale: 1.0, unit: '%'}
  restore_on_close: true    # write the unit's original setpoints back when coolserve stops

# --- REST API and /metrics --------------------------------------------------------------------------
api:
  host: 127.0.0.1           # status, decisions, overrides: keep it on a management network
  port: 8090
