// Minimal stand-ins for the UnityEngine and XR Hands types MirrorLimbHandSender uses, so that
// CI can at least compile the MonoBehaviour with Mono's mcs (not part of the Unity app). They
// mirror the public signatures of UnityEngine 2022.3 / com.unity.xr.hands 1.x; behaviour is
// only what the test driver needs.

using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public class Object { }
    public class Component : Object { }
    public class Behaviour : Component { }
    public class MonoBehaviour : Behaviour { }

    public struct Vector3 { public float x, y, z; }
    public struct Quaternion { public float x, y, z, w; }
    public struct Pose { public Vector3 position; public Quaternion rotation; }

    public static class Debug
    {
        public static void Log(object message) { Console.WriteLine(message); }
        public static void LogWarning(object message) { Console.WriteLine("warning: " + message); }
        public static void LogError(object message) { Console.WriteLine("error: " + message); }
    }

    public static class Application
    {
        public static string persistentDataPath = ".";
    }

    public static class JsonUtility
    {
        public static string ToJson(object obj, bool pretty) { return "{}"; }
        public static T FromJson<T>(string json) where T : new() { return new T(); }
    }

    public static class SubsystemManager
    {
        public static readonly List<object> Instances = new List<object>();
        public static void GetSubsystems<T>(List<T> subsystems)
        {
            subsystems.Clear();
            foreach (var s in Instances) if (s is T) subsystems.Add((T)s);
        }
    }
}

namespace UnityEngine.XR.Hands
{
    public enum XRHandJointID
    {
        Invalid = 0, BeginMarker = 1, Wrist = 1, Palm = 2,
        ThumbMetacarpal, ThumbProximal, ThumbDistal, ThumbTip,
        IndexMetacarpal, IndexProximal, IndexIntermediate, IndexDistal, IndexTip,
        MiddleMetacarpal, MiddleProximal, MiddleIntermediate, MiddleDistal, MiddleTip,
        RingMetacarpal, RingProximal, RingIntermediate, RingDistal, RingTip,
        LittleMetacarpal, LittleProximal, LittleIntermediate, LittleDistal, LittleTip,
        EndMarker,
    }

    public struct XRHandJoint
    {
        public XRHandJointID id;
        public bool valid;
        public Pose pose;
        public bool TryGetPose(out Pose p) { p = pose; return valid; }
    }

    public struct XRHand
    {
        public bool isTracked;
        public XRHandJoint[] joints;
        public XRHandJoint GetJoint(XRHandJointID id) { return joints[(int)id - 1]; }
    }

    public class XRHandSubsystem
    {
        [Flags]
        public enum UpdateSuccessFlags
        {
            None = 0, LeftHandRootPose = 1, LeftHandJoints = 2, RightHandRootPose = 4,
            RightHandJoints = 8, All = 15,
        }

        public enum UpdateType { Dynamic, BeforeRender }

        public bool running { get; set; }
        public XRHand leftHand { get; set; }
        public XRHand rightHand { get; set; }
        public event Action<XRHandSubsystem, UpdateSuccessFlags, UpdateType> updatedHands;

        public void Raise(UpdateSuccessFlags flags, UpdateType type)
        {
            var h = updatedHands;
            if (h != null) h(this, flags, type);
        }
    }
}
