// Streams both hands' 26 OpenXR joints from Unity's XR Hands subsystem to a MirrorLimb daemon
// over UDP, at a fixed rate (60 Hz) that does not depend on the rendering frame rate.
//
// Timing: the XR Hands subsystem updates joint poses on Unity's main thread, once per frame
// (72-90 Hz on PICO). This component copies each update into a small locked buffer together
// with its capture time (Stopwatch, monotonic). A dedicated background thread wakes on an
// absolute 60 Hz schedule (deadline += period, so late wake-ups do not drift the rate), takes
// the newest copy, encodes it with MirrorLimbPacketEncoder and sends it. Rendering hitches only
// delay the *data*, never the send clock; data older than StaleAfterMs is not sent at all, so
// the daemon sees a silent stream (and holds the robot) instead of frozen poses.
//
// Config: Application.persistentDataPath/mirrorlimb.json, e.g.
//   {"host": "192.168.1.20", "port": 8090, "token": "the daemon's token", "legacy": false}
// (on PICO: /sdcard/Android/data/<package>/files/mirrorlimb.json, push it with adb). A missing
// file is created with placeholders and nothing is sent until it is filled in.

using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.IO;
using System.Net;
using System.Net.Sockets;
using System.Threading;
using UnityEngine;
using UnityEngine.XR.Hands;
using Debug = UnityEngine.Debug;

namespace MirrorLimb
{
    [Serializable]
    public class MirrorLimbSenderConfig
    {
        public string host = "192.168.1.20";
        public int port = 8090;
        public string token = "";
        public bool legacy = false;
        public float rateHz = 60f;
    }

    public sealed class MirrorLimbHandSender : MonoBehaviour
    {
        public const string ConfigFileName = "mirrorlimb.json";
        const int JointFloats = MirrorLimbPacketEncoder.JointCount * MirrorLimbPacketEncoder.FloatsPerJoint;
        const long StaleAfterMs = 100;

        // OpenXR joint index i -> Unity XRHandJointID. Unity orders Wrist before Palm; the rest
        // (thumb metacarpal .. little tip) keep the OpenXR order one step later.
        static readonly XRHandJointID[] OpenXrToUnity = BuildJointMap();

        sealed class HandBuffer
        {
            public readonly float[] Joints = new float[JointFloats];
            public uint ValidMask;
            public long CapturedTicks = -1; // Stopwatch ticks; -1: never
        }

        readonly object _lock = new object();
        readonly HandBuffer[] _latest = { new HandBuffer(), new HandBuffer() };
        readonly Stopwatch _clock = Stopwatch.StartNew();
        readonly List<XRHandSubsystem> _found = new List<XRHandSubsystem>();
        XRHandSubsystem _subsystem;
        MirrorLimbSenderConfig _config;
        Thread _thread;
        volatile bool _running;
        volatile bool _paused;

        static XRHandJointID[] BuildJointMap()
        {
            var map = new XRHandJointID[MirrorLimbPacketEncoder.JointCount];
            map[0] = XRHandJointID.Palm;
            map[1] = XRHandJointID.Wrist;
            for (int i = 2; i < map.Length; i++)
                map[i] = (XRHandJointID)((int)XRHandJointID.ThumbMetacarpal + (i - 2));
            return map;
        }

        void OnEnable()
        {
            var cfg = LoadConfig();
            if (cfg != null) StartSending(cfg);
        }

        void OnDisable()
        {
            StopSending();
            Unsubscribe();
        }

        /// <summary>Starts the 60 Hz send thread with <paramref name="cfg"/> (OnEnable does this
        /// with the config file; call it yourself to configure from elsewhere).</summary>
        public void StartSending(MirrorLimbSenderConfig cfg)
        {
            StopSending();
            _config = cfg;
            _running = true;
            _thread = new Thread(SendLoop) { IsBackground = true, Name = "MirrorLimb UDP sender" };
            _thread.Start();
        }

        /// <summary>Stops the send thread; safe to call more than once.</summary>
        public void StopSending()
        {
            _running = false;
            if (_thread != null && !_thread.Join(500)) Debug.LogWarning("MirrorLimb: sender thread did not stop");
            _thread = null;
        }

        void OnApplicationPause(bool paused)
        {
            _paused = paused;
        }

        void Update()
        {
            // The subsystem may appear after start-up (OpenXR initialises late on Android).
            if (_subsystem != null && _subsystem.running) return;
            Unsubscribe();
            SubsystemManager.GetSubsystems(_found);
            foreach (var s in _found)
            {
                if (!s.running) continue;
                _subsystem = s;
                _subsystem.updatedHands += OnUpdatedHands;
                Debug.Log("MirrorLimb: hand tracking subsystem found");
                break;
            }
        }

        void Unsubscribe()
        {
            if (_subsystem != null) _subsystem.updatedHands -= OnUpdatedHands;
            _subsystem = null;
        }

        void OnUpdatedHands(XRHandSubsystem subsystem, XRHandSubsystem.UpdateSuccessFlags flags,
                            XRHandSubsystem.UpdateType updateType)
        {
            // Dynamic: once per frame for game logic (BeforeRender re-predicts for display).
            if (updateType != XRHandSubsystem.UpdateType.Dynamic) return;
            long now = _clock.ElapsedTicks;
            if ((flags & XRHandSubsystem.UpdateSuccessFlags.LeftHandJoints) != 0)
                Capture(subsystem.leftHand, _latest[0], now);
            if ((flags & XRHandSubsystem.UpdateSuccessFlags.RightHandJoints) != 0)
                Capture(subsystem.rightHand, _latest[1], now);
        }

        void Capture(XRHand hand, HandBuffer target, long nowTicks)
        {
            lock (_lock)
            {
                uint mask = 0;
                if (hand.isTracked)
                {
                    for (int i = 0; i < OpenXrToUnity.Length; i++)
                    {
                        int o = i * MirrorLimbPacketEncoder.FloatsPerJoint;
                        Pose pose;
                        if (hand.GetJoint(OpenXrToUnity[i]).TryGetPose(out pose))
                        {
                            // Unity's frame as is (left-handed, Y up); the daemon converts.
                            target.Joints[o] = pose.position.x;
                            target.Joints[o + 1] = pose.position.y;
                            target.Joints[o + 2] = pose.position.z;
                            target.Joints[o + 3] = pose.rotation.x;
                            target.Joints[o + 4] = pose.rotation.y;
                            target.Joints[o + 5] = pose.rotation.z;
                            target.Joints[o + 6] = pose.rotation.w;
                            mask |= 1u << i;
                        }
                        else
                        {
                            Array.Clear(target.Joints, o, MirrorLimbPacketEncoder.FloatsPerJoint);
                        }
                    }
                }
                target.ValidMask = mask;
                target.CapturedTicks = mask != 0 ? nowTicks : -1;
            }
        }

        long TicksToNs(long ticks)
        {
            return (long)(ticks * (1e9 / Stopwatch.Frequency));
        }

        void SendLoop()
        {
            var cfg = _config;
            var joints = new float[JointFloats];
            var packet = new byte[MirrorLimbPacketEncoder.PacketSize];
            var seq = new ulong[2];
            long failures = 0;
            long periodTicks = (long)(Stopwatch.Frequency / Math.Max(1f, Math.Min(cfg.rateHz, 500f)));
            long staleTicks = StaleAfterMs * Stopwatch.Frequency / 1000;
            MirrorLimbPacketEncoder encoder = null;
            Socket socket = null;
            try
            {
                if (!cfg.legacy) encoder = MirrorLimbPacketEncoder.FromToken(cfg.token);
                var target = new IPEndPoint(IPAddress.Parse(cfg.host), cfg.port);
                socket = new Socket(target.AddressFamily, SocketType.Dgram, ProtocolType.Udp);
                long deadline = _clock.ElapsedTicks;
                while (_running)
                {
                    deadline += periodTicks;
                    long wait = deadline - _clock.ElapsedTicks;
                    if (wait > 0) Thread.Sleep((int)(wait * 1000 / Stopwatch.Frequency));
                    else if (-wait > 4 * periodTicks) deadline = _clock.ElapsedTicks; // after a stall: no burst
                    if (_paused) continue;
                    long now = _clock.ElapsedTicks;
                    for (int h = 0; h < 2; h++)
                    {
                        uint mask;
                        long captured;
                        lock (_lock)
                        {
                            var src = _latest[h];
                            mask = src.ValidMask;
                            captured = src.CapturedTicks;
                            Array.Copy(src.Joints, joints, JointFloats);
                        }
                        if (captured < 0 || now - captured > staleTicks) continue;
                        int n = cfg.legacy
                            ? MirrorLimbPacketEncoder.EncodeLegacy((byte)h, joints, packet)
                            : encoder.Encode((byte)h, seq[h]++, (ulong)TicksToNs(captured), mask, joints, packet);
                        try
                        {
                            socket.SendTo(packet, 0, n, SocketFlags.None, target);
                        }
                        catch (SocketException e)
                        {
                            // Wi-Fi roaming or no route yet: keep the schedule, try again next tick.
                            if (failures++ % 600 == 0) Debug.LogWarning("MirrorLimb: send failed: " + e.Message);
                        }
                    }
                }
            }
            catch (Exception e)
            {
                Debug.LogError("MirrorLimb: sender stopped: " + e);
            }
            finally
            {
                if (socket != null) socket.Close();
                if (encoder != null) encoder.Dispose();
            }
        }

        static MirrorLimbSenderConfig LoadConfig()
        {
            string path = Path.Combine(Application.persistentDataPath, ConfigFileName);
            try
            {
                if (!File.Exists(path))
                {
                    File.WriteAllText(path, JsonUtility.ToJson(new MirrorLimbSenderConfig(), true));
                    Debug.LogError("MirrorLimb: wrote a template " + path + "; fill in host, port and token");
                    return null;
                }
                var cfg = JsonUtility.FromJson<MirrorLimbSenderConfig>(File.ReadAllText(path));
                IPAddress ignored;
                if (cfg == null || !IPAddress.TryParse(cfg.host, out ignored) || cfg.port <= 0 || cfg.port > 65535)
                {
                    Debug.LogError("MirrorLimb: " + path + " needs an IP address host and a port in 1..65535");
                    return null;
                }
                if (!cfg.legacy && string.IsNullOrEmpty(cfg.token))
                {
                    Debug.LogError("MirrorLimb: " + path + " has no token (or set legacy: true)");
                    return null;
                }
                Debug.Log("MirrorLimb: sending hands to " + cfg.host + ":" + cfg.port + (cfg.legacy ? " (legacy, unauthenticated)" : ""));
                return cfg;
            }
            catch (Exception e)
            {
                Debug.LogError("MirrorLimb: cannot read " + path + ": " + e.Message);
                return null;
            }
        }
    }
}
