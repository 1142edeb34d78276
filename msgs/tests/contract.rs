//! The message contract beyond the bytes: names, field tables, schemas, topics.

use visdyn_msgs::{msg, schema_of, sensor_msgs, topics, RosMessage, ALL_TYPES};

#[test]
fn ros_and_dds_type_names_follow_the_ros2_mapping() {
    assert_eq!(sensor_msgs::Image::TYPE_NAME, "sensor_msgs/msg/Image");
    assert_eq!(
        sensor_msgs::Image::dds_type_name(),
        "sensor_msgs::msg::dds_::Image_"
    );
    assert_eq!(msg::Gate::dds_type_name(), "visdyn_msgs::msg::dds_::Gate_");
}

#[test]
fn field_tables_list_the_msg_fields_in_order() {
    let names: Vec<_> = sensor_msgs::Image::FIELDS.iter().map(|f| f.name).collect();
    assert_eq!(
        names,
        [
            "header",
            "height",
            "width",
            "encoding",
            "is_bigendian",
            "step",
            "data"
        ]
    );
    let types: Vec<_> = sensor_msgs::CameraInfo::FIELDS
        .iter()
        .map(|f| f.ros_type)
        .collect();
    assert_eq!(
        types[4..8],
        ["float64[]", "float64[9]", "float64[9]", "float64[12]"]
    );
}

#[test]
fn every_message_stamped_by_the_system_starts_with_a_header() {
    for fields in [
        msg::ProjectileArray::FIELDS,
        msg::Gate::FIELDS,
        msg::DynamicsEstimate::FIELDS,
        msg::EpisodeEvent::FIELDS,
    ] {
        assert_eq!(fields[0].name, "header");
        assert_eq!(fields[0].ros_type, "std_msgs/Header");
    }
}

#[test]
fn schemas_hold_the_type_then_each_dependency_once_after_a_delimiter() {
    let s = schema_of("nav_msgs/msg/Odometry").unwrap();
    assert!(s.starts_with(<visdyn_msgs::nav_msgs::Odometry as RosMessage>::MSG_TEXT));
    let delim = format!("{}\nMSG: ", "=".repeat(80));
    let deps: Vec<&str> = s
        .split(&delim)
        .skip(1)
        .map(|part| part.lines().next().unwrap())
        .collect();
    for dep in [
        "std_msgs/msg/Header",
        "builtin_interfaces/msg/Time",
        "geometry_msgs/msg/PoseWithCovariance",
        "geometry_msgs/msg/Pose",
        "geometry_msgs/msg/Point",
        "geometry_msgs/msg/Quaternion",
        "geometry_msgs/msg/TwistWithCovariance",
        "geometry_msgs/msg/Twist",
        "geometry_msgs/msg/Vector3",
    ] {
        assert_eq!(
            deps.iter().filter(|d| **d == dep).count(),
            1,
            "{dep} in {deps:?}"
        );
    }
    assert_eq!(deps.len(), 9);
    assert!(schema_of("no_msgs/msg/Nothing").is_none());
}

#[test]
fn every_topic_has_a_known_type_and_a_schema() {
    assert_eq!(topics::ALL.len(), 10);
    for t in topics::ALL {
        assert!(ALL_TYPES.contains(&t.type_name), "{t:?}");
        assert!(t.schema().is_some());
        assert!(t.name.starts_with('/'));
        assert_eq!(t.dds_name(), format!("rt{}", t.name));
    }
    assert_eq!(topics::CAMERA_IMAGE.name, "/camera/image_raw");
    assert!(!topics::CAMERA_IMAGE.qos.is_reliable());
    assert!(topics::CMD_VEL.qos.is_reliable());
    assert_eq!(topics::CLOCK.type_name, "rosgraph_msgs/msg/Clock");
}

#[test]
fn quaternions_default_to_the_identity_as_the_msg_file_says() {
    let q = visdyn_msgs::geometry_msgs::Quaternion::default();
    assert_eq!((q.x, q.y, q.z, q.w), (0.0, 0.0, 0.0, 1.0));
}

#[test]
fn episode_event_constants_come_from_the_msg_file() {
    assert_eq!(
        [
            msg::EpisodeEvent::RESET,
            msg::EpisodeEvent::GATE_PASSED,
            msg::EpisodeEvent::HIT,
            msg::EpisodeEvent::CRASH,
            msg::EpisodeEvent::DONE
        ],
        [0, 1, 2, 3, 4]
    );
}
